"""Following a log that is still being written: the follower, the early-stop rule, the advisor,
checkpoints (one module each)."""
from .advisor import advise
from .checkpoint import CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from ..earlystop import DEFAULT_TARGETS, EarlyStop
from .follower import Follower, FollowSettings, follow

__all__ = ["CHECKPOINT_VERSION", "DEFAULT_TARGETS", "EarlyStop", "FollowSettings", "Follower", "advise", "follow",
           "load_checkpoint", "save_checkpoint"]
