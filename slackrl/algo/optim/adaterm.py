"""AdaTerm (Ilboudo, Kobayashi & Matsubara, arXiv 2201.06714) for member-batched parameters.

Every parameter has a leading member axis ``M``. Each member's slice is treated as the gradient vector of an
independent run: the dimension-normalised Mahalanobis distance ``D``, the robust weight ``w``, the adaptive rates
and the degrees of freedom ``ν`` are per member and per parameter tensor, as in the paper, which computes them
tensor by tensor. The batched layers hold several networks' tensors in one (M, C, rows, cols) parameter (the
critics are its copies), so there the statistics are per (member, copy): an outlier gradient of Q1 does not
slow Q2 (:func:`~slackrl.algo.optim.base.stat_axes`). ``step`` has shape (M,) and ``dof`` the statistic shape
((M,) or (M, C)), so checkpoint code can slice ``state[p][key][m]``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, NamedTuple

import torch

from slackrl.algo.compiled import scratch_copy
from slackrl.algo.optim.base import BatchedOptimizer
from slackrl.algo.optim.flat import Block, FlatLayout

if TYPE_CHECKING:
    from slackrl.algo.optim.whole_step import WholeStep

# The reference implementation clamps w at float32's smallest normal number before taking its log, so
# w_ν = w - ln w is bounded above by tiny - ln(tiny) ≈ 87.34; that bound normalises the DoF update rate.
_TINY = torch.finfo(torch.float32).tiny
_NEG_LOG_TINY = -math.log(_TINY)


def robust_weight(nu: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Student-t weight of an observation at distance D: w = (ν + 1)/(ν + D), and its maximum (ν + 1)/ν."""
    return (nu + 1.0) / (nu + dist), (nu + 1.0) / nu


def dof_step(nu: torch.Tensor, w: torch.Tensor, w_max: torch.Tensor, k: float, eps: float,
             beta_dof: float) -> torch.Tensor:
    """AdaTerm's degrees-of-freedom update from one observation's weight w (see :class:`AdaTerm`)."""
    w_dof = w - torch.log(w.clamp(min=_TINY))
    w_dof_max = (w_max - torch.log(w_max)).clamp(min=_NEG_LOG_TINY)
    tau_dof = w_dof / w_dof_max * (1.0 - beta_dof)
    nu_target = (k + eps) + (1.0 - k / nu) * (nu + (nu + 2.0) / (nu + 1.0)) / w_dof
    return (1.0 - tau_dof) * nu + tau_dof * nu_target


class AdaTerm(BatchedOptimizer):
    r"""AdaTerm with per-member (and per-copy) statistics and an ``active`` member mask.

    For one member's slice of one parameter tensor (one copy's slice for the batched layers) with d elements, gradient g, state m (first moment),
    v (= σ², the t-distribution scale, initialised to ε²) and ν (the dimension-normalised degrees of freedom,
    initialised to k + ε), one step is (every right-hand side uses the previous state)::

        s   = (g − m)²                                   element-wise
        D   = (1/d) Σ_i s_i / v_i                        dimension-normalised Mahalanobis distance
        w   = (ν + 1) / (ν + D),     w_max = (ν + 1) / ν
        τ   = w / w_max                                  ∈ (0, 1]; τ₁ = τ(1 − β₁), τ₂ = τ(1 − β₂)
        Δs  = max(ε², (s − D v) / ν)                     element-wise
        m  ← (1 − τ₁) m + τ₁ g
        v  ← (1 − τ₂) v + τ₂ (s + Δs)
        w_ν = w − ln max(w, tiny),   w_ν,max = max(w_max − ln w_max, −ln tiny)
        τ_ν = (w_ν / w_ν,max)(1 − β_ν)
        ν* = (k + ε) + (1 − k/ν) (ν + (ν + 2)/(ν + 1)) / w_ν
        ν  ← (1 − τ_ν) ν + τ_ν ν*
        t  ← t + 1
        θ  ← θ − lr · (m / (1 − β₁ᵗ)) / sqrt(v / (1 − β₂ᵗ))

    ``tiny`` is float32's smallest normal number (as in the reference implementation). With
    ``beta_dof = 1`` the DoF stays at k + ε.

    ν and the per-slice chain that moves it (D's weight w, w_max, the DoF rate) are kept in float64 whatever the
    parameters' dtype, as the reference keeps ν in a Python float: from ν ≈ 1 a step changes ν by ~10⁻⁸–10⁻⁴, most
    of which float32 (spacing 1.2·10⁻⁷ near 1) would round away, freezing ν at its start. The moments m, v and the
    element-wise step stay in the parameters' dtype; the per-slice factors are cast to it.

    Argument names and defaults follow the authors' reference implementation (``lr=1e-3``,
    ``betas=(0.9, 0.9)``, ``eps=1e-5``, ``k_dof=1``, ``beta_dof=0.9``). Its optional extras (``weight_decay``,
    ``amsgrad``, ``ini_dof``, ``uncentered``, ``adabias_corr``, all off by default there) are not implemented;
    ``k_dof = inf`` (the Adam-like limit) is not supported. The reference's later revision stores σ² as
    ``exp_var + exp_eps`` (started at 0 and ε²); that sum follows exactly the single recursion for v above.
    """

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.9),
        eps: float = 1e-5,
        k_dof: float = 1.0,
        beta_dof: float = 0.9,
    ) -> None:
        if lr < 0.0:
            raise ValueError(f"invalid learning rate: {lr}")
        if eps <= 0.0:
            raise ValueError(f"invalid eps: {eps}")
        if not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"invalid betas: {betas}")
        if not (0.0 < k_dof < math.inf):
            raise ValueError(f"k_dof must be positive and finite: {k_dof}")
        if not 0.0 <= beta_dof <= 1.0:
            raise ValueError(f"invalid beta_dof: {beta_dof}")
        super().__init__(params, dict(lr=lr, betas=betas, eps=eps, k_dof=k_dof, beta_dof=beta_dof))
        self._flat: dict[int, _FlatState] = {}
        self._whole: list[WholeStep] = []

    def whole_steps(self) -> list[WholeStep]:
        """The unmasked step of each parameter group on whole tensors (:mod:`~slackrl.algo.optim.whole_step`)."""
        from slackrl.algo.optim.whole_step import whole_tensor_step  # it builds on this module's functions

        return [whole_tensor_step(FlatLayout(g["params"]), g["lr"], g["betas"], g["eps"], g["k_dof"], g["beta_dof"])
                for g in self.param_groups]

    def use_whole_steps(self, steps: list[WholeStep]) -> None:
        if len(steps) != len(self.param_groups):
            raise ValueError(f"expected one whole-tensor step per parameter group ({len(self.param_groups)})")
        self._whole = list(steps)

    @torch.no_grad()
    def rehearse_whole_steps(self) -> None:
        """Run each whole-tensor step once on copies of the parameters and the state (zero gradients): compiles it,
        when it is compiled, and changes nothing."""
        for index, (step, group) in enumerate(zip(self._whole, self.param_groups)):
            state = self._flat_state(index)
            params = [scratch_copy(p) for p in group["params"]]
            step(params, [torch.zeros_like(p) for p in params], scratch_copy(state.m), scratch_copy(state.v),
                 scratch_copy(state.nu), state.steps.clone())

    def init_state(self, p: torch.Tensor) -> None:
        """Fresh state of every parameter of ``p``'s group (it is one flat vector): m = 0, v = ε², ν = k + ε, t = 0."""
        self._flat_state(next(i for i, g in enumerate(self.param_groups) if any(q is p for q in g["params"])))

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._flat.clear()
        for i, group in enumerate(self.param_groups):
            if any(self.state[p] for p in group["params"]):
                self._flat_state(i)

    def _flat_state(self, index: int) -> "_FlatState":
        """The flat state of parameter group ``index``, made on first use from whatever per-parameter state exists.

        ``self.state[p]`` holds views into it (``step`` (M,), ``exp_avg``, ``exp_var`` like p, ``dof`` of the
        statistic shape), so checkpoint code can read and write single members' slots as before.
        """
        if index in self._flat:
            return self._flat[index]
        group = self.param_groups[index]
        params, eps, k = group["params"], group["eps"], group["k_dof"]
        flat = _FlatState.fresh(FlatLayout(params), params, eps, k)
        views = zip(params, flat.steps, flat.layout.views(flat.m), flat.layout.views(flat.v),
                    flat.layout.stat_views(flat.nu))
        for p, step, m, v, nu in views:
            old = self.state[p]
            for key, mine in (("step", step), ("exp_avg", m), ("exp_var", v), ("dof", nu)):
                if key in old:
                    mine.copy_(old[key])
            self.state[p] = {"step": step, "exp_avg": m, "exp_var": v, "dof": nu}
        self._flat[index] = flat
        return flat

    @torch.no_grad()
    def step(  # type: ignore[override]
        self, active: torch.Tensor | None = None, closure: Callable[[], torch.Tensor] | None = None
    ) -> torch.Tensor | None:
        """Apply one update to the members where ``active`` (bool, shape (M,)) is True; all when None.

        A parameter without a gradient is left alone (weights, state and step count), as by ``torch.optim``.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for index, group in enumerate(self.param_groups):
            params = group["params"]
            grads = [p.grad for p in params]
            if all(g is None for g in grads):
                continue
            beta1, beta2 = group["betas"]
            eps, k, beta_dof, lr = group["eps"], group["k_dof"], group["beta_dof"], group["lr"]
            state = self._flat_state(index)
            layout, nu, steps = state.layout, state.nu, state.steps
            has_grad = None if all(g is not None for g in grads) else torch.tensor([g is not None for g in grads])
            if self._whole and active is None and has_grad is None:  # the steady state, fused
                self._whole[index](params, grads, state.m, state.v, nu, steps)
                state.set_steps(steps + 1.0, uniform_kept=True)
                continue
            mask = layout.slice_mask(active, has_grad)
            grad_blocks = state.grad_blocks(grads)

            # Robust weight from each member's (and copy's) own Mahalanobis distance, per tensor.
            for b, g_b in zip(state.blocks, grad_blocks):
                torch.sub(g_b, b.m, out=b.work).square_().div_(b.v)
            dist = state.slice_means()
            w, w_max = robust_weight(nu, dist.to(nu.dtype))  # per slice, in ν's float64
            tau = w / w_max
            tau1_slice, tau2_slice = tau * (1.0 - beta1), tau * (1.0 - beta2)
            new_nu = dof_step(nu, w, w_max, k, eps, beta_dof)
            stepped = torch.ones_like(steps, dtype=torch.bool)
            if active is not None:
                stepped = stepped & torch.as_tensor(active, device=steps.device)[None, :]
            if has_grad is not None:
                stepped = stepped & has_grad.to(steps.device)[:, None]
            new_steps = steps + stepped.to(steps.dtype)
            bias1_slice, bias2_slice = state.bias_corrections(new_steps, (beta1, beta2), has_grad is None)
            per_slice = (tau1_slice, 1.0 - tau1_slice, tau2_slice, 1.0 - tau2_slice, dist, nu, bias1_slice, bias2_slice)
            torch.stack([f.to(state.factors.dtype) for f in per_slice], out=state.factors)

            for b, g_b in zip(state.blocks, grad_blocks):  # the element-wise rest, block by block (in cache), in place
                keep = None if mask is None else b.block.column(mask)
                if keep is not None and not keep.any():
                    b.work.zero_()
                    continue
                if keep is not None and keep.all():
                    keep = None
                m_b, v_b, out, s, tmp = b.m, b.v, b.work, b.s, b.tmp
                tau1, retain1, tau2, retain2, dist_b, nu_b, bias1, bias2 = state.columns(b)
                old = None if keep is None else (m_b.clone(), v_b.clone())
                torch.sub(g_b, m_b, out=s).square_()  # s = (g − m)²
                delta = torch.mul(dist_b, v_b, out=tmp)
                torch.sub(s, delta, out=delta).div_(nu_b).clamp_(min=eps**2)  # max(ε², (s − D v)/ν)
                m_b.mul_(retain1).add_(torch.mul(tau1, g_b, out=out))  # m ← (1 − τ₁) m + τ₁ g
                v_b.mul_(retain2).add_(delta.add_(s).mul_(tau2))  # v ← (1 − τ₂) v + τ₂ (s + Δs)
                root = torch.div(v_b, bias2, out=tmp).sqrt_()
                torch.div(m_b, bias1, out=out).div_(root).mul_(lr)  # lr · m̂ / sqrt(v̂)
                if old is not None:
                    assert keep is not None
                    m_b.copy_(torch.where(keep, m_b, old[0]))
                    v_b.copy_(torch.where(keep, v_b, old[1]))
                    out.masked_fill_(~keep, 0.0)
            nu.copy_(new_nu if mask is None else torch.where(mask, new_nu, nu))
            state.set_steps(new_steps, uniform_kept=has_grad is None)
            torch._foreach_sub_(list(params), state.updates)  # θ ← θ − lr · update (bumps their versions)
        return loss


class _BlockViews(NamedTuple):
    """One block of the layout and its (rows, cols) views of the state's element vectors and scratch."""

    block: Block
    tensor: int
    """The tensor the block lies in (its first, for a block that gathers over several)."""
    start: int
    """Where the block starts inside that tensor's elements."""
    m: torch.Tensor
    v: torch.Tensor
    work: torch.Tensor
    s: torch.Tensor
    tmp: torch.Tensor
    columns: tuple[torch.Tensor, ...] | None
    """The step's per-slice factors as this block's (rows, 1) columns (views into ``factors``); None for a block
    that gathers them per element (:attr:`Block.slice_of`)."""


FACTORS = 8
"""Per-slice factors of the element-wise step: τ₁, 1 − τ₁, τ₂, 1 − τ₂, D, ν, 1 − β₁ᵗ, 1 − β₂ᵗ."""


@dataclass
class _FlatState:
    """AdaTerm's state of one parameter group as flat vectors: m and v per element, ν per slice, t per (tensor, member).

    Every buffer a step writes is made once, with its views per block and per tensor, so that a step issues only
    its arithmetic: at small sizes (one member's nets) making views would cost as much as the arithmetic itself.
    """

    layout: FlatLayout
    m: torch.Tensor
    v: torch.Tensor
    nu: torch.Tensor
    steps: torch.Tensor
    work: torch.Tensor
    """Scratch of one element vector: (g − m)²/v, then the scaled step."""
    scratch: torch.Tensor
    """Two block-sized scratch vectors: s = (g − m)², and Δs, then sqrt(v̂)."""
    dist: torch.Tensor
    """D per slice."""
    factors: torch.Tensor
    """(FACTORS, slices): the step's per-slice factors, which the blocks' columns view."""
    blocks: list[_BlockViews] = field(default_factory=list)
    means: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    """Per tensor: its part of ``work`` as (slices, elements) and its part of ``dist``."""
    updates: list[torch.Tensor] = field(default_factory=list)
    """Each tensor's part of ``work``, in its own shape."""
    within_tensors: bool = True
    """Whether every block lies within one tensor (the CPU's layout; the accelerators' one block spans them all)."""
    uniform: bool = False
    """Whether every tensor's step counts equal the first tensor's (as of ``steps`` at version ``checked``)."""
    checked: int = -1

    @classmethod
    def fresh(cls, layout: FlatLayout, params: list[torch.Tensor], eps: float, k: float) -> "_FlatState":
        """m = 0, v = ε², ν = k + ε, t = 0, with every view a step uses."""
        ref = params[0]
        like: dict[str, Any] = dict(dtype=ref.dtype, device=ref.device)
        widest = max(b.hi - b.lo for b in layout.blocks())
        state = cls(
            layout, m=torch.zeros(layout.size, **like), v=torch.full((layout.size,), eps**2, **like),
            nu=torch.full((layout.slices,), k + eps, dtype=torch.float64, device=ref.device),
            steps=torch.zeros(len(params), ref.shape[0], dtype=torch.float32, device=ref.device),
            work=torch.empty(layout.size, **like), scratch=torch.empty(2, widest, **like),
            dist=torch.empty(layout.slices, **like),
            factors=torch.empty(FACTORS, layout.slices, **like),
        )
        for b in layout.blocks():
            s, tmp = (row[: b.hi - b.lo].view(b.rows, b.cols) for row in state.scratch)
            columns = None if b.slice_of is not None else tuple(b.column(row) for row in state.factors)
            tensor = bisect.bisect_right(layout.offsets, b.lo) - 1
            state.blocks.append(_BlockViews(b, tensor, b.lo - layout.offsets[tensor], b.of(state.m), b.of(state.v),
                                            b.of(state.work), s, tmp, columns))
        state.within_tensors = all(b.slice_of is None for b in layout.blocks())
        spans = zip(layout.offsets, layout.offsets[1:], layout.slice_offsets, layout.slice_offsets[1:])
        state.means = [(state.work[a:b].view(d - c, -1), state.dist[c:d]) for a, b, c, d in spans]
        state.updates = layout.views(state.work)
        return state

    def grad_blocks(self, grads: list[torch.Tensor | None]) -> list[torch.Tensor]:
        """Each block's part of the gradients, as (rows, cols): views into the tensors' own gradients where every
        block lies within one tensor (no copy, no extra vector), else blocks of their concatenation."""
        if not self.within_tensors:
            flat = self.layout.flatten(grads, self.m.dtype)
            return [b.block.of(flat) for b in self.blocks]
        flats = [torch.zeros(n, dtype=self.m.dtype, device=self.m.device) if g is None else g.reshape(-1)
                 for g, n in zip(grads, self.layout.numels)]
        return [flats[b.tensor][b.start : b.start + b.block.hi - b.block.lo].view(b.block.rows, b.block.cols)
                for b in self.blocks]

    def slice_means(self) -> torch.Tensor:
        """D: the mean of ``work`` over each slice (one mean per tensor, into its part of ``dist``)."""
        for part, out in self.means:
            torch.mean(part, dim=-1, out=out)
        return self.dist

    def columns(self, b: _BlockViews) -> tuple[torch.Tensor, ...]:
        """The per-slice factors broadcasting over block ``b``."""
        if b.columns is not None:
            return b.columns
        return self.factors[:, b.block.slice_of].view(FACTORS, 1, -1).unbind(0)  # one gather for all factors

    def bias_corrections(self, new_steps: torch.Tensor, betas: tuple[float, float],
                         uniform_kept: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """1 − βᵗ per slice for both betas, from the (tensors, M) step counts ``new_steps``.

        A power over a longer vector takes another (vectorised) kernel whose last bit can differ, so these are
        computed on (M,) rows, as tensor by tensor: one row for all when every tensor has the same counts (the
        usual case, known without reading them back), else one per tensor.
        """
        t = new_steps.clamp(min=1.0).to(self.m.dtype)
        if uniform_kept and self._uniform():
            return tuple((1.0 - beta ** t[0])[self.layout.slice_member] for beta in betas)  # type: ignore[return-value]
        slot = (self.layout.slice_tensor, self.layout.slice_member)
        return tuple(torch.stack([1.0 - beta**row for row in t])[slot] for beta in betas)  # type: ignore[return-value]

    def _uniform(self) -> bool:
        """Whether every tensor's step counts equal the first's: checked again whenever ``steps`` was written
        from outside (checkpoint code writes single members' slots, which bumps its version counter)."""
        if self.checked != self.steps._version:
            self.uniform = bool((self.steps == self.steps[:1]).all())
            self.checked = self.steps._version
        return self.uniform

    def set_steps(self, new_steps: torch.Tensor, uniform_kept: bool) -> None:
        """Store the step counts; ``uniform_kept``: every tensor stepped alike, so uniform counts stay uniform."""
        keep = uniform_kept and self.checked == self.steps._version
        self.steps.copy_(new_steps)
        self.checked = self.steps._version if keep else -1
