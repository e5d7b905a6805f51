"""SITL helpers: the simulated camera on Zenoh (``cade-sim camera``), video streaming
(``cade-sim publish``) and the MAVLink stand-in vehicle.

These modules bridge the simulated world and the live runtime, so unlike the worlds they
import the runtime's Zenoh wire contract (:mod:`cade.runtime.zenoh_io`: keys, frame attachment,
settings). That module imports zenoh, OpenCV and numpy only (no onnxruntime, no torch).
Heavy imports stay inside the ``run`` functions so ``cade-sim --help`` stays quick.
"""
