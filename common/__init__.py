"""tandem's domain: objects, the finger world, grid encoding, networks, explorers, discriminators.

Importing `common` registers the gymnasium environment `tandem/FloatingFinger-v0`. The entry point
is a string so that importing `common` stays cheap (no PyBullet, no torch).
"""

import gymnasium

ENV_ID = "tandem/FloatingFinger-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="common.env:FloatingFingerEnv")
