"""jaxrace: a JAX-accelerated, batched racing simulator and trainer."""

__version__ = "0.1.0"
