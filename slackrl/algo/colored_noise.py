"""Temporally correlated exploration: ε of the rollout's actions drawn as 1/f^β ("coloured") noise along each
episode's steps instead of anew at every step.

Eberhard, Hollenstein, Pinneri and Martius, "Pink Noise Is All You Need: Colored Noise Exploration in Deep
Reinforcement Learning", ICLR 2023: with SAC (and MPO, TD3) on continuous-control tasks, pink noise (β = 1) is a
better default than white (β = 0, SAC's own) or red/Ornstein-Uhlenbeck-like (β = 2); the policy, its ln π and the
update are unchanged, since every ε is still N(0, 1) at each step (only its correlation across steps differs),
and the update's own draws stay white. Their sequence has one episode's length and is drawn anew at each
episode's start, as here. The generator follows the spectral method of Timmer and König, "On generating power law
noise", Astron. Astrophys. 300 (1995): Gaussian Fourier coefficients with amplitude ∝ f^(−β/2), transformed back.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

DEFAULT_SEQUENCE_STEPS = 1000
"""Steps per sequence when the task's episodes have no fixed length (a new one follows when it runs out)."""


def powerlaw_noise(beta: float, steps: int, width: int, generator: torch.Generator) -> torch.Tensor:
    """(steps, width) noise whose power spectrum along the steps is ∝ 1/f^β, every entry N(0, 1) marginally.

    Each column's Fourier coefficient at frequency f_k = k / steps has independent N(0, 1) real and imaginary parts
    times f_k^(−β/2); f_0 (the mean) takes the amplitude of the lowest frequency, 1 / steps, and its imaginary part
    (and the Nyquist term's, for an even number of steps) is zero, as a real sequence's must be. The variance of the
    inverse transform is then the same at every step, (a_0² + 4 Σ a_k² + a_N²) / steps² over the amplitudes a, and
    the sequence is divided by its square root."""
    if steps < 2:
        raise ValueError(f"steps = {steps}: a coloured-noise sequence needs at least 2 steps")
    freqs = torch.fft.rfftfreq(steps, dtype=torch.float64)
    freqs[0] = 1.0 / steps
    amplitude = freqs.pow(-beta / 2.0)
    real = torch.randn(width, len(freqs), generator=generator, dtype=torch.float64, device=generator.device)
    imag = torch.randn(width, len(freqs), generator=generator, dtype=torch.float64, device=generator.device)
    imag[:, 0] = 0.0
    power = amplitude.pow(2)
    power_sum = power[0] + 4.0 * power[1:].sum()
    if steps % 2 == 0:
        imag[:, -1] = 0.0
        power_sum = power_sum - 3.0 * power[-1]  # the Nyquist term enters once, not twice as a pair
    coefficients = torch.complex(real, imag) * amplitude.to(generator.device)
    sequence: torch.Tensor = torch.fft.irfft(coefficients, n=steps, dim=-1) * (steps / power_sum.sqrt().item())
    return sequence.T.float()


class ColoredRolloutNoise:
    """Per member, the ε of its rollout actions: one 1/f^β sequence per episode (:func:`powerlaw_noise`, drawn from
    the member's rollout generator when the episode's first exploring action needs it), consumed a step at a time.
    :meth:`restart` marks a member's episode as new; a member that is not exploring consumes nothing."""

    def __init__(self, beta: float, members: int, width: int, steps: int | None) -> None:
        self.beta, self.width = float(beta), width
        self.steps = steps if steps is not None and steps >= 2 else DEFAULT_SEQUENCE_STEPS
        self.sequences: list[torch.Tensor | None] = [None] * members
        self.cursor = np.zeros(members, dtype=np.int64)

    def restart(self, member: int) -> None:
        """Member ``member`` begins an episode: its next draw starts a new sequence."""
        self.sequences[member] = None

    def draw(self, gens: Sequence[torch.Generator], active: np.ndarray, device: torch.device) -> torch.Tensor:
        """ε of shape (M, 1, width): each active member's next step of its sequence, zeros elsewhere."""
        out = torch.zeros(len(gens), 1, self.width)
        for m in map(int, np.flatnonzero(active)):
            sequence = self.sequences[m]
            if sequence is None or self.cursor[m] >= self.steps:
                sequence = self.sequences[m] = powerlaw_noise(self.beta, self.steps, self.width, gens[m]).cpu()
                self.cursor[m] = 0
            out[m, 0] = sequence[self.cursor[m]]
            self.cursor[m] += 1
        return out.to(device)
