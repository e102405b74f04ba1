"""Physical constants shared by every layer (importable from anywhere, like :mod:`jaxrace.errors`)."""

GRAVITY = 9.81  # m/s^2, the standard gravity every model of the package uses
