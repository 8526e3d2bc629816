"""Mitsuba 3 plugins; they only render (read textures and attributes), never simulate.

One plugin class per module, registered on import for the active variant
(:data:`decaysim.core.backend.PLUGIN_MODULES`), with its parameter table in the module
docstring. The dicts that load them are built in :mod:`decaysim.render.scene`.
"""
