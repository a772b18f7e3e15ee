"""column_query: the opt-in column-selecting reader returns LeRobot's own items, reads 1 image per camera, and can
be switched on for lerobot-train's dataset factory."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.datasets import factory, io_utils
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_policy_advla import column_query
from lerobot_policy_advla.column_query import ColumnQueryLeRobotDataset, ColumnQueryReader

FPS = 10
CAMERAS = {"observation.images.front": (12, 16), "observation.images.wrist": (8, 8)}
EPISODE_LENGTHS = (7, 3, 9)  # one episode shorter than the chunk: padding on both sides
CHUNK = 5
# state looks back (padding at episode starts), action looks ahead (padding at episode ends), one camera too
DELTA_TIMESTAMPS = {
    "observation.state": [-2 / FPS, -1 / FPS, 0.0],
    "action": [i / FPS for i in range(CHUNK)],
    "observation.images.wrist": [-1 / FPS, 0.0],
}


@pytest.fixture(scope="module")
def image_dataset(tmp_path_factory):
    """Cameras as PNG images; every value encodes its global frame index, so a wrong row is visible."""
    root = tmp_path_factory.mktemp("cq") / "ds"
    features = {
        **{k: {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
           for k, (h, w) in CAMERAS.items()},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (3,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/cq", fps=FPS, root=root, features=features, use_videos=False)
    index = 0
    for ep, length in enumerate(EPISODE_LENGTHS):
        for _ in range(length):
            frame = {k: np.full((h, w, 3), 10 * index % 256, dtype=np.uint8) for k, (h, w) in CAMERAS.items()}
            frame["observation.state"] = np.array([index, -index], dtype=np.float32)
            frame["action"] = np.array([index, ep, 0.5], dtype=np.float32)
            frame["task"] = f"task {ep % 2}"
            ds.add_frame(frame)
            index += 1
        ds.save_episode()
    ds.finalize()
    return root


def load(cls, root, episodes=None, **kwargs):
    return cls("local/cq", root=root, episodes=episodes, delta_timestamps=DELTA_TIMESTAMPS, **kwargs)


def assert_items_equal(expected: dict, actual: dict, where: str) -> None:
    assert set(actual) == set(expected), f"{where}: keys {sorted(actual)} != {sorted(expected)}"
    for key, value in expected.items():
        if isinstance(value, torch.Tensor):
            assert actual[key].dtype == value.dtype and actual[key].shape == value.shape, f"{where}: {key}"
            assert torch.equal(actual[key], value), f"{where}: {key} differs"
        else:
            assert actual[key] == value, f"{where}: {key} differs"


@pytest.mark.parametrize("episodes", [None, [2, 0]], ids=["all", "episode_subset"])
@pytest.mark.parametrize("return_uint8", [False, True])
def test_items_equal_stock_lerobot(image_dataset, episodes, return_uint8):
    """Every key of every item (chunks, padding flags at episode ends, images, task) is LeRobot's own."""
    stock = load(LeRobotDataset, image_dataset, episodes, return_uint8=return_uint8)
    ours = load(ColumnQueryLeRobotDataset, image_dataset, episodes, return_uint8=return_uint8)
    assert len(ours) == len(stock) == (sum(EPISODE_LENGTHS) if episodes is None else 16)
    for i in range(len(stock)):
        assert_items_equal(stock[i], ours[i], f"item {i}")
    assert isinstance(ours.reader, ColumnQueryReader)
    assert any(stock[i]["action_is_pad"].any() for i in range(len(stock)))  # the ends were exercised
    assert any(stock[i]["observation.state_is_pad"].any() for i in range(len(stock)))


def test_dataloader_workers_give_the_stock_batches(image_dataset):
    """lerobot-train's default loads in worker processes (`--num_workers=4`): same batches as stock LeRobot."""
    def batches(cls):
        dl = torch.utils.data.DataLoader(load(cls, image_dataset, return_uint8=True), batch_size=4, num_workers=2)
        return list(dl)

    for stock, ours in zip(batches(LeRobotDataset), batches(ColumnQueryLeRobotDataset), strict=True):
        assert_items_equal(stock, ours, "batch")


def expected_action_chunk(index: int) -> tuple[list[float], list[bool]]:
    """The frame indices a chunk at global frame `index` must hold (clamped into its episode) and its padding."""
    ends = np.cumsum(EPISODE_LENGTHS)
    ep = int(np.searchsorted(ends, index, side="right"))
    start, end = int(ends[ep] - EPISODE_LENGTHS[ep]), int(ends[ep])
    return [float(min(index + d, end - 1)) for d in range(CHUNK)], [index + d >= end for d in range(CHUNK)]


def test_action_chunks_hold_the_right_frames(image_dataset):
    """Independent of LeRobot: the action chunk of frame i holds frames i..i+4 of its episode, the last repeated."""
    ds = load(ColumnQueryLeRobotDataset, image_dataset)
    for i in range(len(ds)):
        item = ds[i]
        frames, pad = expected_action_chunk(i)
        assert item["action"][:, 0].tolist() == frames, f"item {i}"
        assert item["action_is_pad"].tolist() == pad, f"item {i}"


class _ShiftedReader(ColumnQueryReader):
    """The bug the tests must catch: every queried row one too far."""

    def _query_hf_dataset(self, query_indices):
        n = len(self.hf_dataset)
        return super()._query_hf_dataset({k: [min(i + 1, n - 1) for i in v] for k, v in query_indices.items()})


def test_the_checks_catch_rows_shifted_by_one(image_dataset):
    stock = load(LeRobotDataset, image_dataset)
    shifted = load(ColumnQueryLeRobotDataset, image_dataset)
    shifted.reader = _ShiftedReader.adopt(shifted.reader)
    with pytest.raises(AssertionError, match="differs"):
        for i in range(len(stock)):
            assert_items_equal(stock[i], shifted[i], f"item {i}")
    frames, _ = expected_action_chunk(0)
    assert shifted[0]["action"][:, 0].tolist() != frames


def count_png_decodes(ds, indices, monkeypatch) -> int:
    calls = []
    original = io_utils.pil_to_chw_tensor
    monkeypatch.setattr(io_utils, "pil_to_chw_tensor", lambda img: calls.append(1) or original(img))
    for i in indices:
        ds[i]
    monkeypatch.setattr(io_utils, "pil_to_chw_tensor", original)
    return len(calls)


def test_reads_one_image_per_camera_frame(image_dataset, monkeypatch):
    """Stock LeRobot 0.6.1 decodes every camera of every queried row; ours only the frames the item returns.

    Per item: 2 cameras at the current frame + the wrist camera's 2 delta frames. Stock also decodes both cameras
    of the 5 action rows and the 3 state rows (+ the wrist query's rows). If the stock count ever drops to ours,
    LeRobot has fixed it: remove column_query.py (see its docstring)."""
    indices = [0, 3, 8]
    ours = count_png_decodes(load(ColumnQueryLeRobotDataset, image_dataset), indices, monkeypatch)
    stock = count_png_decodes(load(LeRobotDataset, image_dataset), indices, monkeypatch)
    assert ours == len(indices) * (2 + 2)
    assert stock == len(indices) * (2 + 2 * (CHUNK + 3 + 2))


def test_switch_for_lerobot_train_factory(monkeypatch, caplog):
    """`install` makes lerobot's dataset factory (lerobot-train's) build the column-query dataset; off by default."""
    assert factory.LeRobotDataset is LeRobotDataset
    try:
        column_query.install()
        column_query.install()  # idempotent
        assert factory.LeRobotDataset is ColumnQueryLeRobotDataset
    finally:
        column_query.uninstall()
    assert factory.LeRobotDataset is LeRobotDataset
    assert column_query.enabled_by_env({}) is False
    assert column_query.enabled_by_env({"ADVLA_COLUMN_QUERY": "0"}) is False
    assert column_query.enabled_by_env({"ADVLA_COLUMN_QUERY": "True"}) is True
    with pytest.raises(ValueError, match="ADVLA_COLUMN_QUERY must be one of"):
        column_query.enabled_by_env({"ADVLA_COLUMN_QUERY": "fast"})
    monkeypatch.setenv("ADVLA_COLUMN_QUERY", "fast")  # at plugin import: an error message, the stock reader
    with caplog.at_level("ERROR", logger="lerobot_policy_advla.column_query"):
        assert column_query.install_from_env() is False
    assert "must be one of" in caplog.text and factory.LeRobotDataset is LeRobotDataset


@pytest.mark.slow  # heavy tier: a fresh interpreter (20 s); the switch itself is tested in-process above
def test_env_var_reaches_the_factory_through_the_plugin_import():
    """What lerobot-train does: import the plugin (`register_third_party_plugins`), then build datasets through
    the factory. Off by default: this test process imported the plugin without the variable."""
    assert factory.LeRobotDataset is LeRobotDataset or os.environ.get("ADVLA_COLUMN_QUERY")
    code = "import lerobot_policy_advla; from lerobot.datasets import factory; print(factory.LeRobotDataset.__name__)"
    env = {**os.environ, "ADVLA_COLUMN_QUERY": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "ColumnQueryLeRobotDataset"
