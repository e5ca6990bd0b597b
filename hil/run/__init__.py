"""The process side of the rig: what turns the pure nodes of :mod:`hil.rig` into a run of OS processes.

Nothing here is imported at package import (``hil --help`` stays fast); import the modules.

Modules
-------
progress
    :class:`Progress`: a dependency-free progress display on stderr for long commands.

See docs/running.md and docs/architecture.md.
"""
