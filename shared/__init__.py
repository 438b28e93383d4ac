"""etdeepc core: the soft-arm twin, SVD-DeePC, event triggering and the message contracts.

Everything here is pure domain code except :mod:`shared.bus`, the only module that talks to
Zenoh. Units are millimetres, radians, seconds and motor steps at every interface.
"""

__version__ = "0.1.0"
