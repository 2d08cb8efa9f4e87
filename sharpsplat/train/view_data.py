"""The training views' pixels, held in memory as their files store them.

Photos are 8-bit, edge maps 16-bit and loss masks 1-bit, but the loss wants float32. Holding
every view as float32 costs 4x (photos), 2x (edge maps) and 4x (masks) the memory: for 300 UAV
photos at 2000x1500 that is 10.8 GB of float32 photos against 2.7 GB of uint8. So each view is
kept in its stored integer type and converted when the loop takes it (one view per step, a
fraction of a millisecond). ``integer / scale`` in float32 is what converting at load time
gave, bit for bit, so training is unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class CompactViews:
    """Per-view integer (or bool) tensors, returned as float32 ``tensor / scale``.

    Args:
        tensors: one tensor per view (any shape; uint8, uint16 or bool), or None for a view
            without one (``get`` returns None for it).
        scales: the full scale of each tensor's integers (255.0 for 8-bit, 65535.0 for
            16-bit, 1.0 for bool): the float value is ``integer / scale``.
    """

    def __init__(self, tensors: Sequence[torch.Tensor | None], scales: Sequence[float]) -> None:
        if len(tensors) != len(scales):
            raise ValueError(f"{len(tensors)} tensors but {len(scales)} scales")
        self._tensors = list(tensors)
        self._scales = [float(s) for s in scales]

    def __len__(self) -> int:
        return len(self._tensors)

    def get(self, i: int) -> torch.Tensor | None:
        """View ``i`` as float32 (same shape and device as stored), or None."""
        t = self._tensors[i]
        if t is None:
            return None
        x = t.to(torch.float32)
        return x if self._scales[i] == 1.0 else x / self._scales[i]

    def stored(self, i: int) -> torch.Tensor | None:
        """View ``i`` as held (integer type)."""
        return self._tensors[i]

    @property
    def nbytes(self) -> int:
        """Bytes held by all views' tensors."""
        return sum(t.numel() * t.element_size() for t in self._tensors if t is not None)
