"""etdeepc core: the soft-arm twin, SVD-DeePC, event triggering and the message contracts.

Only the bus adapter (:mod:`shared.bus`, :mod:`shared.bus_query`, :mod:`shared.bus_session`) talks
to Zenoh. The math modules (``arm``, ``deepc``, ``trigger``, ``metrics``, ``references``) are pure;
the episode runners over a remote plant and solver (:mod:`shared.agent_episode`,
:mod:`shared.remote_plant`) keep time and wait, but reach the transport only through the ports
they are given; data sets, recordings and training runs read and write their own files. Units are
millimetres, radians, seconds and motor steps at every interface.
"""

__version__ = "0.1.0"
