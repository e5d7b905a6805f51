"""cade: the deployment runtime, safety shield and training code for vision-driven UAV river
following.

One import package; its layers, bottom to top (docs/architecture.md):
``cade.contract`` → ``cade.shield`` → ``cade.runtime`` → ``cade.server`` → the command-line
entry points. ``cade.sim`` and ``cade.export`` are tools beside them that use the contract and
the runtime's public parts.
"""

__version__ = "0.2.0"
