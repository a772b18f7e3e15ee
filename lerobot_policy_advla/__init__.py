"""ADVLA (Action Draft and Verify) as a LeRobot policy plugin: ``--policy.type=advla``.

Importing the package only registers the config and the processor steps with LeRobot and adds ADVLA's sections to LeRobot's model card for ADVLA configs (`hub.install`); the model code (torch modules, transformers) is imported on first use of `ADVLAPolicy`.
"""

from . import hub
from .configuration_advla import ADVLAConfig
from .processor_advla import make_advla_pre_post_processors, make_advla_pre_post_processors_from_pretrained

__all__ = ["ADVLAConfig", "ADVLAPolicy", "make_advla_pre_post_processors",
           "make_advla_pre_post_processors_from_pretrained"]
__version__ = "0.1.0"

hub.install()  # LeRobot's model card (lerobot-train --policy.push_to_hub) gets ADVLA's sections: hub.py


def __getattr__(name: str):
    if name == "ADVLAPolicy":
        from .modeling_advla import ADVLAPolicy

        return ADVLAPolicy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
