"""gms_jax: collision-free dual-arm control in JAX/MJX.

Layers (see DESIGN.md): robot -> geometry -> perception -> distance -> control -> sim ->
sweep -> export. rerun-sdk is imported only by `gms_jax.viz`, so the package runs without it.
"""

__version__ = "0.1.0"
