"""cade simulated worlds: CliffCircular-v1 and RiverFollow (numpy only), camera renderer,
SITL helpers. Importing this package registers the Gymnasium ids."""

from gymnasium.envs.registration import register, registry

if "CliffCircular-v1" not in registry:
    register(id="CliffCircular-v1", entry_point="cade.sim.cliff_circular:CliffCircularEnv")
if "RiverFollow-v0" not in registry:
    register(id="RiverFollow-v0", entry_point="cade.sim.river.env:RiverFollowEnv")
