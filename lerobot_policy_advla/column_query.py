"""Opt-in: read only the queried columns of the future frames of an image-stored LeRobotDataset (LeRobot 0.6.1).

The problem. For every key with delta timestamps (ADVLA: `action`, `chunk_size` future frames) LeRobot 0.6.1's
`DatasetReader._query_hf_dataset` asks the HF dataset for `hf_dataset[key][rows]`. The dataset carries a custom
format (`set_transform(hf_transform_to_torch)`), and for such a dataset `datasets.Column.__getitem__` fetches the
whole rows ("the formatting transform may require all columns") and only then picks the column. On a dataset whose
cameras are stored as `image` (PNG in the parquet files) that decodes every camera image of every chunk row to keep
one action vector: 1 + `chunk_size` PNG decodes per camera per sample instead of 1. Video-stored datasets do not
pay this (their rows hold no pixels). Upstream: lerobot issues #4392 and #2895, fix in PR #4314 (unreleased when
this was written).

The fix here. :class:`ColumnQueryReader` subclasses LeRobot's reader and overrides only `_query_hf_dataset`: each
queried key is read from `hf_dataset.select_columns([key])`, a view of the same memory-mapped Arrow table that keeps
the dataset's transform, so the returned tensors are LeRobot's own, row for row (tests/test_column_query.py checks
every key of every item against the stock dataset, padding flags included). Everything else (index clamping at
episode ends, `*_is_pad`, video decoding, image transforms) stays LeRobot's code. :class:`ColumnQueryLeRobotDataset`
is a `LeRobotDataset` that uses this reader.

Switching it on. Off by default. Either build `ColumnQueryLeRobotDataset(...)` yourself (same arguments as
`LeRobotDataset`), or set ``ADVLA_COLUMN_QUERY=1`` in the environment of `lerobot-train`: `lerobot-train` imports
this plugin before it builds its dataset, and the plugin then makes `lerobot.datasets.factory` (the module whose
`make_dataset` / `make_train_eval_datasets` lerobot-train calls) build `ColumnQueryLeRobotDataset` instead of
`LeRobotDataset`. Nothing else in LeRobot is touched. Remove this module once a LeRobot release contains the fix.
"""

from __future__ import annotations

import logging
import os

import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

logger = logging.getLogger(__name__)

ENV_VAR = "ADVLA_COLUMN_QUERY"
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"", "0", "false", "no", "off"}


class ColumnQueryReader(DatasetReader):
    """LeRobot's `DatasetReader`, except that delta-timestamp queries read only the queried key's column."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._column_views: dict[str, tuple] = {}  # key -> (the HF dataset it was made from, its one-column view)

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
        """{key: (len(indices), ...) tensor} for every non-video key of `query_indices` (absolute frame indices)."""
        to_relative = self._absolute_to_relative_idx
        result = {}
        for key, indices in query_indices.items():
            if key in self._meta.video_keys:
                continue  # decoded from the video files by `_query_videos`
            rows = indices if to_relative is None else [to_relative[i] for i in indices]
            result[key] = torch.stack(self._column_view(key)[rows][key])
        return result

    def _column_view(self, key: str):
        """`hf_dataset.select_columns([key])`, cached per loaded HF dataset (it is rebuilt if the dataset reloads)."""
        source, view = self._column_views.get(key, (None, None))
        if source is not self.hf_dataset:
            view = self.hf_dataset.select_columns([key])  # same Arrow table, same custom transform
            self._column_views[key] = (self.hf_dataset, view)
        return view

    @classmethod
    def adopt(cls, reader: DatasetReader) -> ColumnQueryReader:
        """A `ColumnQueryReader` with the state (metadata, loaded HF dataset, delta indices, ...) of `reader`."""
        if isinstance(reader, cls):
            return reader
        adopted = cls.__new__(cls)  # not __init__: the state is `reader`'s, nothing is loaded twice
        adopted.__dict__.update(reader.__dict__)
        adopted._column_views = {}
        return adopted


class ColumnQueryLeRobotDataset(LeRobotDataset):
    """`LeRobotDataset` whose delta-timestamp queries read only the queried columns (see the module docstring).

    Same constructor and items as `LeRobotDataset`. LeRobot builds its reader in `__init__` and again, lazily, in
    `_ensure_reader` (e.g. after `finalize()`); every item goes through `_ensure_reader`, which hands out the
    column-selecting reader.
    """

    def _ensure_reader(self) -> DatasetReader:
        reader = super()._ensure_reader()
        if not isinstance(reader, ColumnQueryReader):
            reader = self.reader = ColumnQueryReader.adopt(reader)
        return reader


def enabled_by_env(environ: dict[str, str] | None = None) -> bool:
    """Whether ``ADVLA_COLUMN_QUERY`` asks for the column query (1/true/yes/on; unset, 0/false/no/off: no)."""
    value = (os.environ if environ is None else environ).get(ENV_VAR, "").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ValueError(f"{ENV_VAR} must be one of {sorted(_TRUE | _FALSE - {''})} or unset. Got {value!r}.")


def install() -> None:
    """Make `lerobot.datasets.factory` (lerobot-train's dataset factory) build `ColumnQueryLeRobotDataset`.

    Idempotent; undo with :func:`uninstall`. Only that module's `LeRobotDataset` name is rebound.
    """
    from lerobot.datasets import factory

    if factory.LeRobotDataset is not ColumnQueryLeRobotDataset:
        factory.LeRobotDataset = ColumnQueryLeRobotDataset
        logger.info("%s: lerobot's dataset factory builds ColumnQueryLeRobotDataset", ENV_VAR)


def uninstall() -> None:
    """Give `lerobot.datasets.factory` back LeRobot's own `LeRobotDataset`."""
    from lerobot.datasets import factory

    factory.LeRobotDataset = LeRobotDataset


def install_from_env() -> bool:
    """`install()` if ``ADVLA_COLUMN_QUERY`` asks for it (called when the plugin is imported); returns whether.

    A value that is not a yes/no is logged as an error and leaves LeRobot's reader in place: raising here would
    fail the plugin's import, which LeRobot only logs, and `--policy.type=advla` would become "an invalid choice".
    """
    try:
        wanted = enabled_by_env()
    except ValueError as err:
        logger.error("%s The column query stays off.", err)
        return False
    if wanted:
        install()
    return wanted
