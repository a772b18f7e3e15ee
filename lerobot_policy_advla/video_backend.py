"""One line instead of LeRobot's ~60-line torchcodec traceback when FFmpeg's shared libraries are missing.

LeRobot 0.6.1 picks its video decoder in `lerobot.utils.import_utils.get_safe_default_video_backend`: it tries
to import torchcodec and, when that fails (torchcodec's wheel is installed but no FFmpeg 4-8 shared library is
on the machine), logs the whole load error (one traceback per FFmpeg version) and falls back to pyav. It does
this for every `DatasetConfig` and `LeRobotDataset` it builds, so every CLI prints it, often several times.

LeRobot's own check stays in charge (the backend it picks is unchanged: pyav); importing this plugin only
installs a logging filter that turns the first such warning into one line and drops the repeats.
"""

from __future__ import annotations

import logging

LEROBOT_LOGGER = "lerobot.utils.import_utils"
_MARKER = "'torchcodec' is installed but cannot be loaded"
ONE_LINE = (
    "torchcodec is installed but cannot load (usually: no FFmpeg 4-8 shared libraries on this machine), so LeRobot "
    "decodes video with pyav. To use torchcodec, install FFmpeg (e.g. `apt-get install ffmpeg`); "
    "`python -c 'import torchcodec'` shows the full error."
)


class TorchcodecFallbackFilter(logging.Filter):
    """Replaces LeRobot's torchcodec load-failure warning by `ONE_LINE` the first time, drops it afterwards."""

    def __init__(self) -> None:
        super().__init__()
        self.seen = False

    def filter(self, record: logging.LogRecord) -> bool:
        if _MARKER not in str(record.msg):
            return True
        if self.seen:
            return False
        self.seen = True
        record.msg, record.args, record.exc_info, record.exc_text = ONE_LINE, None, None, None
        return True


def install() -> TorchcodecFallbackFilter:
    """Install the filter once per process (idempotent); returns it."""
    logger = logging.getLogger(LEROBOT_LOGGER)
    for f in logger.filters:
        if isinstance(f, TorchcodecFallbackFilter):
            return f
    f = TorchcodecFallbackFilter()
    logger.addFilter(f)
    return f
