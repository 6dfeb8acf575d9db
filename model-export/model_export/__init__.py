"""The RSU actor network and its export to `onnx/pareto.onnx` (tensor contract: onnx/README.md).

Importing the package registers the Gymnasium environment `rsu/Intersection-v0` (`model_export.env`).
"""

from model_export.env import ENV_ID, register_envs
from model_export.networks import Actor

register_envs()

__all__ = ["ENV_ID", "Actor", "register_envs"]
