"""Recipe CLIs, one module per job, reached through ``torchrl-skills <job>`` (see :mod:`.cli`).

Installed as ``torchrl_skills.recipes``. Each module has a typed config, ``PRESETS`` with
``smoke`` / ``cpu`` / ``paper``, and ``main(cfg) -> dict`` of final metrics.
"""
