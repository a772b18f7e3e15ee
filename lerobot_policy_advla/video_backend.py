"""Quiet video recording: `quiet_video_encoding()` keeps a recording's output to its errors.

LeRobot encodes each camera with SVT-AV1 through pyav, and without this every saved episode prints the encoder's
~22-line banner, libav's "[mp4 @ 0x...] Starting second pass" line (LeRobot's encoder thread restores FFmpeg's own
log callback, which prints at INFO) and a Hugging Face `datasets` "Map" progress bar. Errors still print.

LeRobot's torchcodec load-failure warning is left alone: LeRobot logs it in two lines without a traceback
(tests/test_setup.py checks that it stays that short).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
from collections.abc import Iterator

AV_LOG_ERROR = 16  # libavutil/log.h


def _libavutil_paths() -> list[str]:
    """The libavutil shared libraries pyav loaded: its wheel's `av.libs/` (or the system one it links)."""
    import av

    found = glob.glob(os.path.join(os.path.dirname(os.path.dirname(av.__file__)), "av.libs", "libavutil*.so*"))
    if not found and os.path.exists("/proc/self/maps"):
        with open("/proc/self/maps") as maps:
            found = sorted({line.split()[-1] for line in maps if "libavutil" in line})
    return found


def _set_libav_level(level: int) -> int | None:
    """av_log_set_level(level) in every libavutil pyav uses; returns the previous level (None: not found)."""
    previous = None
    for path in _libavutil_paths():
        with contextlib.suppress(OSError, AttributeError):
            lib = ctypes.CDLL(path)
            previous = lib.av_log_get_level() if previous is None else previous
            lib.av_log_set_level(level)
    return previous


@contextlib.contextmanager
def quiet_video_encoding() -> Iterator[None]:
    """While recording a LeRobotDataset: encoder banners, libav INFO lines and `datasets` progress bars off.

    SVT-AV1 reads `SVT_LOG` once per process when it first logs, so a user's own `SVT_LOG` is kept and this one
    (1 = errors only) stays set after the block. libav's level and the progress bars are restored on exit.
    """
    import datasets

    os.environ.setdefault("SVT_LOG", "1")
    bars_were_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    previous = _set_libav_level(AV_LOG_ERROR)
    try:
        yield
    finally:
        if previous is not None:
            _set_libav_level(previous)
        if bars_were_on:
            datasets.enable_progress_bars()
