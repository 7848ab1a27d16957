"""The shipped profiles as package data (installed as ``stsi_profiles``).

This folder is the repository's ``profiles/``; ``pyproject.toml`` maps it to the package
name ``stsi_profiles`` so a wheel carries it and :func:`stsi_physics.schema.profile_dir`
finds it through :mod:`importlib.resources` (an editable install maps it to this folder).
"""
