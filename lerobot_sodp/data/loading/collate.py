"""A batch gathered in one call that goes through torch's default collate unchanged.

torch's DataLoader calls `dataset.__getitems__(indices)` and passes its result, a list of samples, to
`collate_fn`: `default_collate` stacks the samples key by key, which costs as much as gathering them one by
one. `__getitems__` therefore returns one `BatchRow` per index, a read-only view of the gathered batch, and
`BatchRow` is registered in `default_collate_fn_map` (the extension point torch documents in
`torch.utils.data._utils.collate.collate`): a list of the rows of one batch, in order, collates to that batch
itself, the dict `default_collate` would have stacked. Any other list of rows (a subset, a reordering)
collates sample by sample, as for plain dicts.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

from torch.utils.data._utils.collate import collate, default_collate_fn_map


class _Batch:
    __slots__ = ("data", "size")

    def __init__(self, data: dict[str, Any], size: int):
        self.data, self.size = data, size


class BatchRow(Mapping):
    """Sample `position` of a gathered batch: `row[key]` is `batch[key][position]`."""

    __slots__ = ("_batch", "position")

    def __init__(self, batch: _Batch, position: int):
        self._batch, self.position = batch, position

    def __getitem__(self, key: str) -> Any:
        return self._batch.data[key][self.position]

    def __iter__(self) -> Iterator[str]:
        return iter(self._batch.data)

    def __len__(self) -> int:
        return len(self._batch.data)


def batch_rows(data: dict[str, Any], size: int) -> list[BatchRow]:
    """The rows of a batch whose values are tensors (size, ...) or lists of `size` items."""
    batch = _Batch(data, size)
    return [BatchRow(batch, i) for i in range(size)]


def collate_batch_rows(rows: list[BatchRow], *, collate_fn_map: dict[type, Callable] | None = None) -> dict:
    first = rows[0]
    batch = first._batch
    if len(rows) == batch.size and all(r._batch is batch and r.position == i for i, r in enumerate(rows)):
        return dict(batch.data)
    return {key: collate([r[key] for r in rows], collate_fn_map=collate_fn_map) for key in first}


default_collate_fn_map[BatchRow] = collate_batch_rows
