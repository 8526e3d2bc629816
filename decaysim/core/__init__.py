"""Core model: the static :class:`~decaysim.core.body.LayeredBody`, the dynamic
:class:`~decaysim.core.body.BodyState`, the external :class:`~decaysim.core.conditions.Conditions`
and the material atlas of the weathering fields; plus what every stage uses: units
(:mod:`.units`), declarative parameter validation (:mod:`.config`) and the Dr.Jit/Mitsuba
backend (:mod:`.backend`)."""
