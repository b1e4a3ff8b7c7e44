"""lerobot-sodp: SODP (sub-optimal diffusion planner) as a LeRobot policy plugin.

Importing this package registers, with cheap imports only, the `sodp` policy config and our env configs
(`metaworld_state`, `adroit`); the processors are LeRobot's registered default steps. The planner network and
the MuJoCo envs load only when used.
"""

from lerobot_sodp.cli_errors import install_excepthook
from lerobot_sodp.configuration_sodp import SODPConfig
from lerobot_sodp.envs.adroit_config import AdroitEnvConfig
from lerobot_sodp.envs.metaworld_config import MetaworldStateEnvConfig

__version__ = "0.1.0"

# lerobot-train / lerobot-eval import the plugin: a user error in our configs then ends in one line there too.
install_excepthook()

__all__ = ["AdroitEnvConfig", "MetaworldStateEnvConfig", "SODPConfig", "__version__"]
