"""safety: the bounded avoidance law (16)-(18), its parameter design (Section 4.3, App. C), and
the safety-filter interface every shield of the package plugs into
(:mod:`unicycle_env.safety.base`)."""

from .avoidance_filter import AvoidanceFilter
from .base import (
    SHIELD_ALIASES,
    FilterInputs,
    NoFilter,
    SafetyFilter,
    filter_name,
    filter_names,
    make_filter,
    register_filter,
    unregister_filter,
)
from .cbf import CBFQPFilter

__all__ = ["SafetyFilter", "FilterInputs", "NoFilter", "AvoidanceFilter", "CBFQPFilter",
           "register_filter",
           "unregister_filter", "make_filter", "filter_names", "filter_name", "SHIELD_ALIASES"]
