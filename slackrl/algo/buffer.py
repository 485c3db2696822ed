"""Per-member replay buffers in one preallocated block (float32, on the learner's device).

Each observation is stored once. A member's ring is a stream of observation rows: row i holds s_t of the
transition stored at slot i, and row i + 1 holds s_{t+1} — the next transition's s_t within an episode, or,
after an episode's last step, an extra row with its final observation that starts no transition (it
keeps truncated episodes' bootstrap targets exact). So next_obs is never stored; it is obs[i + 1].
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import numpy as np
import torch

from slackrl.errors import SlackrlError


def ring_slots(capacity: int) -> int:
    """Rows for ``capacity`` transitions plus headroom for the final rows of episode ends."""
    return capacity + max(capacity // 10, 16)


def raw_bytes(capacity: int, obs_dim: int, act_dim: int) -> int:
    """Storage of one member's ring: float32 s, a, r, terminated per row and a 1-byte validity flag."""
    return ring_slots(capacity) * ((obs_dim + act_dim + 2) * 4 + 1)



class StatesBetween(NamedTuple):
    """The states inside n-step transitions, s_{t+1} … s_{t+n−1} (M, B, n − 1, |S|), and the discount γ^k of each
    (M, B, n − 1), 0 past the K steps a transition sums (its state there is zeros)."""

    obs: torch.Tensor
    discount: torch.Tensor


class Batch(NamedTuple):
    """Transitions, each field (M, B, ·): s, a, r, s', whether the episode truly terminated at s', and the discount
    of the bootstrap from s' (None: the run's γ, one-step transitions; γ^K for n-step ones).

    n-step transitions also carry the states in between (:class:`StatesBetween`), so the target can add the entropy
    bonus of acting there."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    term: torch.Tensor
    discount: torch.Tensor | None = None
    between: StatesBetween | None = None

    def bootstrap_discount(self, gamma: float) -> float | torch.Tensor:
        """The discount of each bootstrap: ``gamma`` for one-step transitions, else their own γ^K."""
        return gamma if self.discount is None else self.discount

    def zeros_like(self) -> Batch:
        """A batch of zeros of this one's shapes (what compiling the update needs, and nothing stored)."""
        between = None if self.between is None else StatesBetween(*map(torch.zeros_like, self.between))
        discount = None if self.discount is None else torch.zeros_like(self.discount)
        obs, act, rew, next_obs, term = map(torch.zeros_like, self[:5])
        return Batch(obs, act, rew, next_obs, term, discount, between)


class ReplayBuffer:
    """M independent rings of transitions (s, a, r, s', terminated) with s' read from the next row.

    Storage is (M, slots, ·) float32, allocated uninitialised so untouched capacity costs no memory.
    Each member has its own write position and fill level; ``valid[m, i]`` (host memory) says whether row i
    starts a stored transition. Sampling draws each member's indices from that member's own generator
    (uniformly over its valid rows), so a member's minibatches never depend on its group.
    """

    def __init__(self, members: int, capacity: int, obs_dim: int, act_dim: int, device: torch.device | str = "cpu",
                 n_step: int = 1, gamma: float = 0.99, states_between: bool = True):
        if n_step < 1:
            raise SlackrlError(f"n_step = {n_step}: expected a positive integer")
        self.members, self.capacity = members, capacity
        self.n_step = n_step
        self.states_between = states_between and n_step > 1  # n-step batches carry StatesBetween
        # γ^k for k = 0..n, in float64 then float32 as the rewards are stored
        self.discounts = torch.tensor([gamma ** k for k in range(n_step + 1)], device=device).float()
        self.slots = ring_slots(capacity)
        self.device = torch.device(device)
        self.obs = torch.empty(members, self.slots, obs_dim, device=self.device)
        self.act = torch.empty(members, self.slots, act_dim, device=self.device)
        self.rew = torch.empty(members, self.slots, device=self.device)
        self.term = torch.empty(members, self.slots, device=self.device)
        self.valid = np.zeros((members, self.slots), dtype=bool)
        self.pos = np.zeros(members, dtype=np.int64)  # the row the next transition's s_t goes to
        self.filled = np.zeros(members, dtype=np.int64)  # rows written so far (≤ slots)
        self.open = np.zeros(members, dtype=bool)  # row pos already holds s_t (the episode goes on)
        self._rows = torch.arange(members, device=self.device)

    @property
    def size(self) -> np.ndarray:
        """Stored transitions per member."""
        return np.asarray(self.valid.sum(axis=1))

    def _write_rows(self, members: np.ndarray, rows: np.ndarray, obs: np.ndarray) -> None:
        """Observation rows; a row overwritten no longer starts a transition."""
        self.obs[torch.as_tensor(members, device=self.device), torch.as_tensor(rows, device=self.device)] = (
            torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device))
        self.valid[members, rows] = False
        self.filled[members] = np.minimum(np.maximum(self.filled[members], rows + 1), self.slots)

    def add(self, members: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray,
            term: np.ndarray, ended: np.ndarray) -> None:
        """Append one transition for each listed member (arrays are indexed like ``members``).

        ``ended[k]``: this step ended the episode (terminated or truncated); the next transition of that
        member starts a new episode, so its s_t gets a row of its own.
        """
        members = np.asarray(members, dtype=np.int64)
        if len(members) == 0:
            return
        ended = np.asarray(ended, dtype=bool)
        starts = ~self.open[members]
        if starts.any():
            self._write_rows(members[starts], self.pos[members[starts]], np.asarray(obs)[starts])
        rows = self.pos[members]
        nxt = (rows + 1) % self.slots
        self._write_rows(members, nxt, next_obs)
        r, c = torch.as_tensor(members, device=self.device), torch.as_tensor(rows, device=self.device)

        def as_t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

        self.act[r, c] = as_t(act)
        self.rew[r, c] = as_t(rew)
        self.term[r, c] = as_t(term)
        self.valid[members, rows] = True
        # after an episode end, row nxt keeps the final observation and the next episode starts one row on
        self.pos[members] = np.where(ended, (nxt + 1) % self.slots, nxt)
        self.open[members] = ~ended

    def sample(self, batch_size: int, rngs: Sequence[np.random.Generator], active: np.ndarray) -> Batch:
        """A minibatch (M, B, ·); indices of member m come from rngs[m], drawn only where active[m]."""
        idx = np.zeros((self.members, batch_size), dtype=np.int64)
        for m in np.flatnonzero(active):
            idx[m] = self._draw(int(m), batch_size, rngs[int(m)])
        if self.n_step > 1:
            return self._gather_n_step(idx)
        return self._gather(self._rows[:, None], torch.as_tensor(idx, device=self.device))

    def _gather_n_step(self, rows: np.ndarray) -> Batch:
        """The n-step transitions starting at ``rows`` (M, B) of every member: rewards summed with γ^k while row t + k
        starts a transition of the same episode (a row that starts none ends it: an episode's final row, or the row
        the open episode writes next) and no step before terminated; s' = s_{t+K}, discount γ^K; with
        ``states_between``, s_{t+1} … s_{t+n−1} and their γ^k (:class:`StatesBetween`)."""
        members, member_rows = self._rows[:, None], np.arange(self.members)[:, None]
        at = torch.as_tensor(rows, device=self.device)
        ret, term = self.rew[members, at], self.term[members, at]  # copies (advanced indexing), summed into in place
        steps = torch.ones_like(at)
        going = term == 0
        mid_obs, mid_discount = [], []
        for k in range(1, self.n_step):
            ahead = (rows + k) % self.slots
            going &= torch.as_tensor(self.valid[member_rows, ahead], device=self.device)
            at_k = torch.as_tensor(ahead, device=self.device)
            rew_k, term_k = self.rew[members, at_k], self.term[members, at_k]
            ret += torch.where(going, self.discounts[k] * rew_k, 0.0)
            term = torch.where(going, term_k, term)
            steps += going
            if self.states_between:  # s_{t+k}, where the agent acted inside the K steps; zeros past them
                mid_obs.append(torch.where(going[..., None], self.obs[members, at_k], 0.0))
                mid_discount.append(torch.where(going, self.discounts[k], 0.0))
            going &= term_k == 0
        between = StatesBetween(torch.stack(mid_obs, dim=2), torch.stack(mid_discount, dim=2)) if mid_obs else None
        return Batch(obs=self.obs[members, at], act=self.act[members, at], rew=ret,
                     next_obs=self.obs[members, (at + steps) % self.slots], term=term, discount=self.discounts[steps],
                     between=between)

    def _gather(self, members: torch.Tensor | int, rows: torch.Tensor) -> Batch:
        """The transitions starting at ``rows`` of ``members`` (any indices torch broadcasts); s' is the next row."""
        return Batch(
            obs=self.obs[members, rows],
            act=self.act[members, rows],
            rew=self.rew[members, rows],
            next_obs=self.obs[members, (rows + 1) % self.slots],
            term=self.term[members, rows],
        )

    def _draw(self, m: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform over member m's valid rows: draw over the filled rows, redraw the few that start nothing."""
        filled, valid = max(int(self.filled[m]), 1), self.valid[m]
        if not valid.any():
            return np.zeros(batch_size, dtype=np.int64)
        idx = rng.integers(0, filled, size=batch_size)
        bad = ~valid[idx]
        while bad.any():
            idx[bad] = rng.integers(0, filled, size=int(bad.sum()))
            bad = ~valid[idx]
        return idx

    def transitions(self, m: int) -> Batch:
        """Member m's stored transitions with s' spelled out, in row order (for tests and inspection)."""
        return self._gather(m, torch.as_tensor(np.flatnonzero(self.valid[m]), device=self.device))

    def member_state(self, m: int) -> dict[str, Any]:
        """Member m's written rows and ring state (for checkpoints)."""
        n = int(self.filled[m])
        return {
            "obs": self.obs[m, :n].cpu().clone(), "act": self.act[m, :n].cpu().clone(),
            "rew": self.rew[m, :n].cpu().clone(), "term": self.term[m, :n].cpu().clone(),
            "valid": torch.from_numpy(self.valid[m, :n].copy()), "pos": int(self.pos[m]), "filled": n,
            "open": bool(self.open[m]), "slots": self.slots,
        }

    def load_member_state(self, m: int, state: dict[str, Any]) -> None:
        """Restore member m from :meth:`member_state` output; the next add starts a new episode. A ring that never
        filled may go into a larger one (a run continued to a longer budget): its rows, write position and draws
        (uniform over the rows written) are the same there."""
        n = int(state["filled"])
        saved_slots = state.get("slots")
        grows = isinstance(saved_slots, int) and n < saved_slots < self.slots
        if saved_slots != self.slots and not grows:
            raise SlackrlError(f"checkpoint replay buffer has {saved_slots} rows, this run's has {self.slots} "
                               "(another buffer_size or budget, or a checkpoint from an older slackrl)")
        for name in ("obs", "act", "rew", "term"):
            getattr(self, name)[m, :n] = state[name].to(self.device)
        self.valid[m] = False
        self.valid[m, :n] = state["valid"].numpy()
        self.filled[m] = n
        # an episode cut by the checkpoint: its pending next row stays as a final row
        self.pos[m] = (int(state["pos"]) + (1 if state["open"] else 0)) % self.slots
        self.open[m] = False

    @property
    def nbytes(self) -> int:
        """Raw size of the storage in bytes (the device tensors and the host validity mask)."""
        return sum(t.numel() * t.element_size() for t in (self.obs, self.act, self.rew, self.term)) + self.valid.nbytes
