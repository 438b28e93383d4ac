"""Typed settings of one Zenoh session, turned into Zenoh configuration entries (no zenoh import here)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.limits import WaitSeconds
from shared.topics import DEFAULT_ARM, check_arm_id

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
RUNTIME_ENV = "ZENOH_RUNTIME"
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")  # <protocol>/<address>[?<metadata>][#<config>]
# Zenoh's runtimes handed over to "app". Sending ("tx") keeps its own pool: a routing task that
# blocks on a full send queue must not sit on the only thread that can drain that queue.
_HANDED_OVER = ("rx", "acc", "net")
MAX_IO_THREADS = 64  # more threads than that only cost memory (and the OS may refuse them)
IO_THREADS_HELP = ("worker threads of one pool that runs Zenoh's receive, accept, network and application work in "
                   "this process (fewest thread hand-offs per message; sending keeps its own pool; only for "
                   "processes whose other threads never hold the GIL for long); 0: Zenoh's default pools. Applies "
                   "from the first session of a process; ZENOH_RUNTIME in the environment wins")
SHARED_MEMORY_HELP = ("let Zenoh hand payloads over 3 KB to sessions on the same host through shared memory; off: "
                      "every message crosses its link, as between hosts (Zenoh sets the memory up when the first "
                      "such payload goes out, which stalls that message by 10-25 ms)")


class BusConfig(BaseModel):
    """How a service joins the bus. Every service's settings class extends this.

    Without ``zenoh_config`` every option applies; with it, the file comes first and only the
    options given explicitly (command line, environment, constructor) override it.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["client", "peer", "router"] = Field("client", description="Zenoh session mode")
    connect: list[str] = Field([DEFAULT_ENDPOINT], description="endpoints to connect to, e.g. tcp/host:7447")
    listen: list[str] = Field([], description="endpoints to listen on (routers and peers)")
    multicast_scouting: bool = Field(False, description="discover peers by UDP multicast (off: explicit endpoints)")
    connect_timeout_s: WaitSeconds = Field(10.0, description="give up connecting to the router after this long, s")
    zenoh_config: Path | None = Field(None, description="Zenoh JSON5 file applied before the options above")
    arm_id: str = Field(DEFAULT_ARM, description="arm the keys belong to: softarm/<arm_id>/...")
    io_threads: int = Field(0, ge=0, le=MAX_IO_THREADS, description=IO_THREADS_HELP)
    shared_memory: bool = Field(False, description=SHARED_MEMORY_HELP)

    @field_validator("arm_id")
    @classmethod
    def _arm(cls, value: str) -> str:
        return check_arm_id(value)

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if not _ENDPOINT.match(endpoint):
                raise ValueError(f"{endpoint!r} is not an endpoint <protocol>/<address>, e.g. tcp/host:7447")
        return value

    def bus_config(self) -> BusConfig:
        """Just the bus fields (settings classes carry more)."""
        fields = set(BusConfig.model_fields)
        config = BusConfig.model_validate(self.model_dump(include=fields))
        object.__setattr__(config, "__pydantic_fields_set__", self.model_fields_set & fields)
        return config

    def runtime_spec(self) -> str | None:
        """The ``ZENOH_RUNTIME`` value for ``io_threads`` (RON: receive, accept and network handed over to
        ``app``; the send runtime keeps Zenoh's own pool)."""
        if self.io_threads == 0:
            return None
        handovers = ", ".join(f"{name}: (handover: app)" for name in _HANDED_OVER)
        return f"({handovers}, app: (worker_threads: {self.io_threads}))"

    def zenoh_entries(self) -> dict[str, str]:
        """Configuration entries (path -> JSON5 value) to insert into the Zenoh config, in order."""
        given = self.model_fields_set if self.zenoh_config is not None else set(BusConfig.model_fields)
        entries: dict[str, str] = {}
        if "mode" in given:
            entries["mode"] = json.dumps(self.mode)
        if "multicast_scouting" in given:
            entries["scouting/multicast/enabled"] = json.dumps(self.multicast_scouting)
            if not self.multicast_scouting:
                entries["scouting/delay"] = "0"  # nothing to wait for when nobody is scouted
        # A router only dials out when told to (meshing with other routers), never to the client default.
        dial = "connect" in self.model_fields_set if self.mode == "router" else "connect" in given
        if dial and self.connect:
            entries["connect/endpoints"] = json.dumps(self.connect)
        if "connect_timeout_s" in given and self.mode != "router":
            entries["connect/timeout_ms"] = json.dumps(int(self.connect_timeout_s * 1000))
        if "listen" in given and self.listen:
            entries["listen/endpoints"] = json.dumps(self.listen)
        if "shared_memory" in given:
            entries["transport/shared_memory/enabled"] = json.dumps(self.shared_memory)
        return entries


def router_config(listen: list[str], arm_id: str = DEFAULT_ARM, io_threads: int = 0) -> BusConfig:
    """Settings of an embedded router listening on ``listen`` (no multicast, dials nowhere)."""
    return BusConfig(mode="router", listen=listen, arm_id=arm_id, multicast_scouting=False, io_threads=io_threads)
