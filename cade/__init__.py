"""cade: the deployment runtime, safety shield and training code for vision-driven UAV river
following.

One import package; its layers, bottom to top (docs/architecture.md):
``cade.contract`` → ``cade.shield`` → ``cade.runtime`` → ``cade.server`` → the command-line
entry points. ``cade.sim`` and ``cade.export`` are tools beside them that use the contract and
the runtime's public parts.
"""

__version__ = "0.2.0"

import os as _os

# onnxruntime (1.29+) sends usage telemetry and, when it cannot write its device id under $HOME,
# prints a warning line that breaks the one-line-error rule. The runtime talks to nobody but
# its camera, vehicle and operator: telemetry is off unless the user sets the variable.
_os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
