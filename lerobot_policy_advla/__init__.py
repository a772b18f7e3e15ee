"""ADVLA (Action Draft and Verify) as a LeRobot policy plugin: ``--policy.type=advla``.

Importing the package only registers the config and the processor steps with LeRobot; the model code (torch modules, transformers) is imported on first use of `ADVLAPolicy`.
"""

from . import video_backend
from .configuration_advla import ADVLAConfig
from .processor_advla import make_advla_pre_post_processors

__all__ = ["ADVLAConfig", "ADVLAPolicy", "make_advla_pre_post_processors"]
__version__ = "0.1.0"

video_backend.install()  # LeRobot's torchcodec load failure: one line, not a 60-line traceback per dataset


def __getattr__(name: str):
    if name == "ADVLAPolicy":
        from .modeling_advla import ADVLAPolicy

        return ADVLAPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
