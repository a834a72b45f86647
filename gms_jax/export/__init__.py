"""Export of trained weights and tuned parameters to the real-time controller's bundle."""

from gms_jax.export.bundle import ExportConfig, export_bundle, load_params, params_dict
from gms_jax.export.onnx import mlp_to_onnx, onnx_parity

__all__ = ["ExportConfig", "export_bundle", "load_params", "mlp_to_onnx", "onnx_parity",
           "params_dict"]  # fmt: skip
