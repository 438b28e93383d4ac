"""etdeepc core: the soft-arm twin, SVD-DeePC, event triggering and the message contracts.

Everything here is pure domain code except the bus adapter (:mod:`shared.bus` and
:mod:`shared.bus_query`), the only code that talks to Zenoh. Units are millimetres, radians,
seconds and motor steps at every interface.
"""

__version__ = "0.1.0"
