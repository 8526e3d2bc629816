"""Files: atomic writes (:mod:`.atomic`), EXR/PLY/tet-mesh I/O and checkpoints (:mod:`.files`),
the run folder, its only reader and writer (:mod:`.run_folder`), exports for other tools (glTF,
USD, Mitsuba XML; :mod:`.export`) and the package's own data files (:mod:`.package_data`)."""
