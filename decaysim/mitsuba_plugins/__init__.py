"""Mitsuba 3 plugins; they only render (read textures and attributes), never simulate."""
