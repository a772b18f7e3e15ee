"""ADVLA (Action Draft and Verify) as a LeRobot policy plugin: ``--policy.type=advla``.

Importing the package only registers the config, the processor steps and the `advla_metaworld` env config with
LeRobot; the model code (torch modules, transformers) is imported on first use of `ADVLAPolicy`.
"""

import os

from . import metaworld_env  # registers --env.type=advla_metaworld
from . import video_backend
from .configuration_advla import ADVLAConfig
from .processor_advla import make_advla_pre_post_processors

__all__ = ["ADVLAConfig", "ADVLAPolicy", "make_advla_pre_post_processors"]
__version__ = "0.1.0"

video_backend.install()  # LeRobot's torchcodec load failure: one line, not a 60-line traceback per dataset
if os.environ.get("ADVLA_COLUMN_QUERY"):  # opt-in: lerobot-train reads only the action column of future frames
    from . import column_query

    column_query.install_from_env()


def __getattr__(name: str):
    if name == "ADVLAPolicy":
        from .modeling_advla import ADVLAPolicy

        return ADVLAPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
