"""The paper's bounded avoidance law (16)–(18) as a safety filter: :class:`AvoidanceFilter`.

Registered as ``"avoidance"`` (``shield=True`` means it). Per vehicle, against every sensed
entity's estimate: the true gradient of (17) (the sign of (18) corrected, notes §1), composed
over several entities by the world's rule (:data:`unicycle_env.safety.avoidance.RULES`), then
law (16) ``u = u^o − (‖∇V‖/mu_bar) u^o − ∇V``. The math is
:func:`unicycle_env.safety.avoidance.shielded_input`; the world's compiled filter stage runs the
same elementwise functions (:meth:`AvoidanceFilter.compiled`) unless a subclass overrides
``filter``.
"""

from __future__ import annotations

import numpy as np

from .avoidance import shielded_input
from .base import CompiledFilter, FilterInputs, SafetyFilter, inherits, register_filter

__all__ = ["AvoidanceFilter"]


@register_filter("avoidance")
class AvoidanceFilter(SafetyFilter):
    """Law (16) of the paper with the design of Section 4.3 (``inputs.r, R, h, K_a``).

    Diagnostics: ``V``, the largest avoidance value (17) over the sensed entities
    [m^2/s^2] (0 when nothing is sensed). Active where the filter is on and some estimate lies
    within R; elsewhere u = u^o bit for bit.
    """

    diagnostics = ("V",)
    uses_rule = True

    def filter(self, inputs: FilterInputs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Law (16) against every sensed entity (:func:`~.avoidance.shielded_input`): u [m/s^2]
        ``(B, N, 2)``, ``active`` and ``V`` ``(B, N)``."""
        rel = inputs.offsets
        mask = inputs.sensed & inputs.on[..., None]
        u, _, values = shielded_input(inputs.u_nominal, rel, mask, inputs.r, inputs.R,
                                      inputs.h, inputs.mu_bar, inputs.K_a, inputs.rule)
        active = np.any(mask & (np.linalg.norm(rel, axis=-1) < inputs.R), axis=-1)
        V = values.max(axis=-1) if values.shape[-1] else np.zeros(active.shape)
        return u, {"active": active, "V": V}

    def compiled(self) -> CompiledFilter | None:
        """The compiled paper's law, unless ``filter`` or ``diagnostics`` were changed."""
        if inherits(self, _ORIGINALS) and self.diagnostics == ("V",):
            return CompiledFilter("avoidance")
        return None


_ORIGINALS = {"filter": AvoidanceFilter.filter}
"""What the compiled stage stands for (a subclass's or a patch's own runs its Python)."""
