"""The six handover processes, one package each, plus the composition that starts them.

A service package never imports another service package: services talk only through the
messages in ``shared``. Composition (the CLI, the launcher, later the lockstep bench) lives at
this level and is the only code that imports several services.
"""
