"""The run engine: phases, declared interlocks, the program under amplitude control,
listeners and operator messages (docs/controller.md).

Modules: :mod:`~stsi_hil.run.engine` (:class:`~stsi_hil.run.engine.RunEngine`, the loop
and its phases), :mod:`~stsi_hil.run.program` (program, hold, move),
:mod:`~stsi_hil.run.interlocks` (checks and tiers), :mod:`~stsi_hil.run.listeners`,
:mod:`~stsi_hil.run.messages`.
"""
