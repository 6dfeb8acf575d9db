"""The RSU actor network and its export to `onnx/pareto.onnx` (tensor contract: onnx/README.md)."""

from model_export.networks import Actor

__all__ = ["Actor"]
