"""AdaTerm's step written on whole vectors, for ``torch.compile`` to fuse (``compile = "on"``).

:class:`~slackrl.algo.optim.adaterm.AdaTerm`'s eager step is tuned for eager kernels: in-place ops block by block so
its ~14 passes per element stay in cache. Under inductor the same recursion is better written plainly on the flat
state, with no scratch and no ``out=``: inductor fuses it into one reduction per tensor (the distance D), a few tiny
kernels for the per-slice float64 chain of ν, and one element-wise kernel over the flat vector (moments, Δs and the
step).
It is used for the steady state only (every member active, every parameter with a gradient); a masked step, a
parameter without a gradient and the first step (which makes the state) run the eager code. The arithmetic is the
eager step's, in the same dtypes (ν's chain in float64, the factors cast to the parameters' dtype), so the two
agree to rounding (fused kernels reorder float32 sums); ``tests/test_compile.py`` holds them within a tolerance.
"""

from __future__ import annotations

from typing import Callable

import torch

from slackrl.algo.optim.adaterm import dof_step, robust_weight
from slackrl.algo.optim.flat import FlatLayout

WholeStep = Callable[[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                     None]
"""``step(params, grads, m, v, nu, steps)``: the flat state (m, v per element, ν per slice, t per (tensor, member))
updated in place, and the parameters moved; ``steps`` is read, not written (the caller counts)."""


def whole_tensor_step(layout: FlatLayout, lr: float, betas: tuple[float, float], eps: float, k: float,
                      beta_dof: float) -> WholeStep:
    """AdaTerm's unmasked step for the tensors of ``layout`` as one function of whole vectors (see the module
    docstring); the layout and the hyperparameters are constants of the function, so a compiled graph has them
    baked in.

    The gradients are laid end to end like the state, each slice's statistic is one mean per tensor (as in the eager
    step), and the per-slice factors are gathered per element, so the element-wise rest is one pass over the flat
    vector whatever the number of tensors: a graph of a few dozen nodes, quick to compile."""
    beta1, beta2 = betas
    means = list(zip(layout.offsets, layout.offsets[1:], layout.slice_counts))
    splits = list(zip(layout.offsets, layout.offsets[1:], layout.shapes))
    lengths = [n // c for n, c in zip(layout.numels, layout.slice_counts)]
    device = layout.slice_member.device
    slice_of = torch.arange(layout.slices, device=device).repeat_interleave(
        torch.tensor(lengths, device=device)[layout.slice_tensor])
    slot = (layout.slice_tensor, layout.slice_member)

    def step(params: list[torch.Tensor], grads: list[torch.Tensor], m: torch.Tensor, v: torch.Tensor,
             nu: torch.Tensor, steps: torch.Tensor) -> None:
        dtype = m.dtype
        g = torch.cat([x.reshape(-1) for x in grads]).to(dtype)
        s = (g - m).square()
        ratio = s / v
        dist = torch.cat([ratio[a:b].view(c, -1).mean(-1) for a, b, c in means])
        w, w_max = robust_weight(nu, dist.to(nu.dtype))
        tau = w / w_max
        tau1, tau2 = tau * (1.0 - beta1), tau * (1.0 - beta2)
        t = (steps + 1.0).to(dtype)
        per_slice = (tau1, 1.0 - tau1, tau2, 1.0 - tau2, dist, nu, (1.0 - beta1**t)[slot], (1.0 - beta2**t)[slot])
        factors = torch.stack([f.to(dtype) for f in per_slice])[:, slice_of]  # each per element
        tau1_e, retain1, tau2_e, retain2, dist_e, nu_e, bias1, bias2 = factors.unbind(0)
        spread = ((s - dist_e * v) / nu_e).clamp(min=eps**2)
        m_next = m * retain1 + tau1_e * g
        v_next = v * retain2 + (spread + s) * tau2_e
        update = (m_next / bias1) / (v_next / bias2).sqrt() * lr
        nu.copy_(dof_step(nu, w, w_max, k, eps, beta_dof))
        m.copy_(m_next)
        v.copy_(v_next)
        torch._foreach_sub_(params, [update[a:b].view(shape) for a, b, shape in splits])

    return step
