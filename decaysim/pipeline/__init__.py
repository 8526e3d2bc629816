"""Pipeline: TOML scenarios (:mod:`.scenario`), the timeline of phases and events
(:mod:`.timeline`), the pictures of a run (stage renders, contact sheets, time-lapse, plots;
:mod:`.pictures`), the standalone weathering tool (:mod:`.weather`) and dask scale-out
(:mod:`.distributed`)."""
