"""Reader for existing LeRobot datasets (v3.0) through a `DatasetMapping`.

LeRobot 0.7 reads codebase v3.0 only. Older datasets are refused with the exact commands that
convert them (`version_error`); nothing is converted behind the user's back, since the v2.0 -> v2.1
step needs another lerobot version and pushes to the Hub.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..episode import RawEpisode
from ..pipeline import ConversionError
from .mapped import mapped_episode
from .mappings import DatasetMapping, find_mapping

logger = logging.getLogger(__name__)

SUPPORTED_VERSION = "v3.0"


def version_error(repo_id: str, version: str, root: str | Path | None) -> ConversionError:
    """The refusal for a pre-v3.0 dataset, with the commands that convert it."""
    root_arg = f"--root={root}" if root else "--root=<local folder>"
    v21_to_v30 = f"python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id={repo_id} {root_arg} --push-to-hub=false"
    if version.startswith("v2.1"):
        steps = f"Convert it in place with lerobot 0.7.1:\n    {v21_to_v30}"
    elif version.startswith("v2.0") or version.startswith("v1"):
        steps = (
            "It needs two steps:\n"
            "  1. v2.0 -> v2.1, with lerobot 0.3.3 in a separate environment (the script loads the dataset from the "
            "Hub and pushes the result back, so run it on a copy you can write to):\n"
            "    pip install 'lerobot==0.3.3' && python -m lerobot.datasets.v21.convert_dataset_v20_to_v21 "
            "--repo-id=<your copy of " + repo_id + ">\n"
            f"  2. v2.1 -> v3.0, with lerobot 0.7.1:\n    {v21_to_v30}"
        )
    else:
        steps = "Only v3.0 datasets can be read by lerobot 0.7.1."
    return ConversionError(
        f"{repo_id} is a LeRobotDataset {version}; lerobot 0.7.1 (and this converter) read {SUPPORTED_VERSION} only. "
        f"{steps}\nThen rerun advla-port-xarm with --root pointing at the converted folder."
    )


def _local_version(root: Path) -> str | None:
    info = root / "meta" / "info.json"
    if not info.is_file():
        return None
    return json.loads(info.read_text()).get("codebase_version")


def _hub_version(repo_id: str, revision: str | None) -> str | None:
    try:
        from huggingface_hub import hf_hub_download

        path = hf_hub_download(repo_id, "meta/info.json", repo_type="dataset", revision=revision)
    except Exception as err:  # noqa: BLE001 - only used to word the error we are about to raise
        logger.debug("could not read %s info.json: %s", repo_id, err)
        return None
    return json.loads(Path(path).read_text()).get("codebase_version")


def _to_hwc_uint8(image: Any) -> np.ndarray:
    """LeRobot returns images as float (C, H, W) in [0, 1]; the pipeline wants (H, W, 3) uint8."""
    array = image.numpy() if hasattr(image, "numpy") else np.asarray(image)
    if array.ndim == 3 and array.shape[0] in (1, 3) and array.shape[-1] not in (1, 3):
        array = np.transpose(array, (1, 2, 0))
    if array.dtype != np.uint8:
        array = np.clip(np.round(array * 255.0), 0, 255).astype(np.uint8)
    if array.shape[-1] == 1:
        array = np.repeat(array, 3, axis=-1)
    return array


class LeRobotSource:
    """Episodes of a v3.0 LeRobot dataset, mapped to the canonical schema.

    Args:
        repo_id: Hub id (also used to pick the mapping when `mapping` is None).
        root: local dataset folder; without it the dataset is downloaded from the Hub.
        mapping: a `DatasetMapping` or its name; default: the one registered for `repo_id`.
        episodes: episode indices to read (default all).
        revision: Hub revision.
        video_backend: LeRobot's decoder ("torchcodec" or "pyav"); None lets LeRobot choose.
    """

    kind = "lerobot"

    def __init__(
        self,
        repo_id: str,
        root: str | Path | None = None,
        mapping: DatasetMapping | str | None = None,
        episodes: list[int] | None = None,
        revision: str | None = None,
        video_backend: str | None = None,
    ):
        self.repo_id = repo_id
        self.video_backend = video_backend
        self.root = None if root is None else Path(root).expanduser()
        try:
            base = find_mapping(mapping or repo_id) if not isinstance(mapping, DatasetMapping) else mapping
        except KeyError as err:
            raise ConversionError(str(err.args[0])) from err
        self.mapping = base.with_keys("lerobot")
        for note in self.mapping.assumptions:
            logger.warning("mapping %s assumes: %s", self.mapping.name, note)
        self.dataset = self._open(episodes, revision)
        features = self.dataset.meta.features
        missing = sorted(k for k in self.mapping.source_keys() if k not in features)
        if missing:
            raise ConversionError(
                f"{repo_id}: mapping {self.mapping.name!r} needs {missing}, which the dataset does not have. Its features: "
                + ", ".join(f"{k} {tuple(v['shape'])}" for k, v in features.items())
                + ". Pick another --mapping."
            )
        self.episode_indices = list(episodes) if episodes is not None else list(range(self.dataset.meta.total_episodes))
        self._cached_row: int | None = None
        self._cached_item: dict[str, Any] = {}

    def _open(self, episodes: list[int] | None, revision: str | None):
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.utils import CompatibilityError

        if self.root is not None:
            if not self.root.exists():
                raise ConversionError(f"dataset folder {self.root} (--source-root) does not exist.")
            version = _local_version(self.root)
            if version is None:
                raise ConversionError(f"{self.root} is not a LeRobot dataset (no meta/info.json).")
            if version != SUPPORTED_VERSION:
                raise version_error(self.repo_id, version, self.root)
        try:
            return LeRobotDataset(
                self.repo_id, root=self.root, episodes=episodes, revision=revision, video_backend=self.video_backend
            )
        except (CompatibilityError, NotImplementedError) as err:
            version = _hub_version(self.repo_id, revision) or "older than v3.0"
            raise version_error(self.repo_id, version, self.root) from err

    def __len__(self) -> int:
        return len(self.episode_indices)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "input": self.repo_id,
            "root": None if self.root is None else str(self.root),
            "codebase_version": SUPPORTED_VERSION,
            "source_fps": self.dataset.meta.fps,
            "mapping": self.mapping.describe(),
        }

    def _item(self, row: int) -> dict[str, Any]:
        """`dataset[row]`, cached for the last row: one item decodes every camera, and the writer asks for
        each camera of a frame in turn."""
        if self._cached_row != row:
            self._cached_item, self._cached_row = self.dataset[row], row
        return self._cached_item

    def episodes(self) -> Iterator[RawEpisode]:
        meta = self.dataset.meta
        numeric = sorted({take.key for take in self.mapping.fields.values()})
        tasks = {int(idx): task for task, idx in zip(meta.tasks.index, meta.tasks["task_index"], strict=True)}
        table = self.dataset.hf_dataset.with_format("numpy")
        # hf_dataset rows of the selected episodes are contiguous; map absolute index -> row.
        offsets = self.dataset.absolute_to_relative_idx
        for ep in self.episode_indices:
            info = meta.episodes[ep]
            start, stop = int(info["dataset_from_index"]), int(info["dataset_to_index"])
            rows = range(start, stop) if offsets is None else range(offsets[start], offsets[start] + stop - start)
            chunk = table[rows.start : rows.stop]
            columns = {key: np.stack(chunk[key]).reshape(len(rows), -1) for key in numeric}
            t = np.asarray(chunk["timestamp"], dtype=np.float64).reshape(-1)
            task_ids = np.asarray(chunk["task_index"]).reshape(-1)
            frames = {
                key: (t, lambda i, row0=rows.start, key=key: _to_hwc_uint8(self._item(row0 + i)[key]))
                for key in self.mapping.cameras.values()
            }
            yield mapped_episode(
                self.mapping,
                f"{self.repo_id}#episode_{ep}",
                columns,
                t,
                frames,
                tasks.get(int(task_ids[0])) if len(task_ids) else None,
                {"episode_index": ep},
            )
