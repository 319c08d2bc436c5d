"""lqr-safety-filter: an LQR-barrier safety filter between a learned policy and a robot."""

from .config import ConfigError, FilterConfig, load_config
from .decision import Decision, Mode, Reason
from .design import Design
from .safety_filter import SafetyFilter

__all__ = [
    "ConfigError",
    "Decision",
    "Design",
    "FilterConfig",
    "Mode",
    "Reason",
    "SafetyFilter",
    "load_config",
]
