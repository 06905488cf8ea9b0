"""Parameters that live in one flat tensor, so that an optimiser step, a gradient clip, a zeroing and a Polyak
update are one operator each instead of one per parameter tensor.

A STAR critic has ~110 parameter tensors; per update, Adam's per-tensor step counters, the clip's norms, the
zeroing and the target update were ~1,700 of ~8,200 operators (the rest of the update is the maths). Each
parameter keeps its identity (its module, name and state dict are unchanged): its ``data`` becomes a view into
``FlatParameters.data`` and its ``grad`` a view into ``FlatParameters.grad``, which autograd accumulates into in
place. The optimiser is given the flat tensor.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class FlatParameters:
    """``params`` (same dtype and device) re-pointed into one flat ``data`` tensor and one flat ``grad`` tensor.

    ``data`` is the tensor to optimise (its ``grad`` is ``grad``). Call :meth:`zero_grad` before a backward pass:
    it zeroes the flat gradient (a parameter that gets no gradient keeps zeros, which Adam turns into a zero step
    while its moments are zero, as for an untouched parameter) and points back any gradient that was set to
    ``None`` or replaced. A parameter whose ``data`` was replaced no longer trains: :meth:`check` raises then.
    """

    def __init__(self, params: Sequence[torch.Tensor], requires_grad: bool = True) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("FlatParameters: no parameters")
        dtypes = {p.dtype for p in self.params}
        devices = {p.device for p in self.params}
        if len(dtypes) != 1 or len(devices) != 1:
            raise ValueError(f"FlatParameters: one dtype and device needed, got {dtypes} on {devices}")
        self.sizes = [p.numel() for p in self.params]
        with torch.no_grad():
            self.data = torch.cat([p.detach().reshape(-1) for p in self.params])
        self.grad = torch.zeros_like(self.data) if requires_grad else None
        for p, data in zip(self.params, self._views(self.data), strict=True):
            p.data = data
        self._grad_views = self._views(self.grad) if self.grad is not None else []
        self.zero_grad()

    def _views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        return [part.view_as(p) for part, p in zip(flat.split(self.sizes), self.params, strict=True)]

    def slices(self) -> list[tuple[int, int]]:
        """(start, end) of each parameter in the flat tensor, in ``params`` order."""
        ends = torch.tensor(self.sizes).cumsum(0).tolist()
        return [(end - size, end) for size, end in zip(self.sizes, ends, strict=True)]

    def zero_grad(self) -> None:
        """Zero the flat gradient; a gradient someone set to ``None`` (``optimizer.zero_grad()``) or replaced is
        pointed back into it first."""
        if self.grad is None:
            return
        self.grad.zero_()
        if self.data.grad is not self.grad:
            self.data.grad = self.grad
        for p, grad in zip(self.params, self._grad_views, strict=True):
            if p.grad is not grad:
                p.grad = grad

    def check(self) -> None:
        """Raise if a parameter's data no longer lives in the flat tensor (someone replaced it)."""
        for p, data in zip(self.params, self._views(self.data), strict=True):
            if p.data_ptr() != data.data_ptr():
                raise RuntimeError("FlatParameters: a parameter's data was replaced; it no longer trains")


def gradients_as_vector(params: Sequence[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The gradients of ``params`` that exist, and them concatenated into one vector (a data-parallel exchange
    sends one message per gradient phase, not one per tensor)."""
    grads = [p.grad for p in params if p.grad is not None]
    return grads, torch.cat([g.reshape(-1) for g in grads]) if grads else torch.zeros(0)


def write_vector_into(grads: Sequence[torch.Tensor], flat: torch.Tensor) -> None:
    """Copy ``flat`` (laid out as :func:`gradients_as_vector` made it) back into ``grads``, in place."""
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset:offset + n].view_as(g))
        offset += n


def flat_grad_norm(flats: Sequence[FlatParameters]) -> torch.Tensor:
    """The 2-norm of all the flat gradients together."""
    norms = [torch.linalg.vector_norm(f.grad) for f in flats if f.grad is not None]
    return torch.linalg.vector_norm(torch.stack(norms)) if len(norms) > 1 else norms[0]


def clip_flat_grads(flats: Sequence[FlatParameters], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` over flat gradients: scale them by min(1, max_norm / (norm + 1e-6));
    returns the norm before clipping."""
    norm = flat_grad_norm(flats)
    if max_norm > 0:
        scale = torch.clamp(max_norm / (norm + 1e-6), max=1.0)
        for f in flats:
            if f.grad is not None:
                f.grad.mul_(scale)
    return norm
