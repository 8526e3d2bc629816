"""Rendering with Mitsuba 3: scene construction, cameras, lights and the per-frame renderer
that maps optical inputs to Mitsuba parameters by name (:mod:`.scene`). The Mitsuba/Dr.Jit
set-up itself is :mod:`decaysim.core.backend`."""
