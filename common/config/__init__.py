"""Every parameter of tandem, typed, with its default and its help; imported by every room.

A deployment is described by one `TandemConfig`. It is built from a preset, then a TOML file,
then command-line overrides of the form ``section.field=value``, each layer replacing what the one
before set, and checked in one pass before any service starts. Its parts live apart, one
module each, and are imported by their own names (this package re-exports nothing):

    schema.py      the dataclasses: every field's type, default and help (`field_help`)
    presets.py     PRESETS, the named starting points, several derived from others (`_derived`)
    modes.py       what a config's mode implies: which learners train, what ends an episode, the
                   teacher's weight at a version
    validation.py  `validate`: every value's range and every combination that cannot run
    build.py       `build_config` (preset, TOML file, overrides, validation), TOML out
                   (`to_toml`, `preset_file_text`), the retired fields old files may still hold

Each imports only modules listed above it and, below the config, `common.registry`: the names a
setting takes from a user (explorers, discriminators, network architectures) are declared there,
in a module that imports nothing, so that the config stays cheap to import (the launcher and the
router load it and never torch or PyBullet).
"""
