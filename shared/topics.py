"""Every key expression of the system and the message model bound to it.

Keys run general to specific: ``softarm/<arm_id>/<component>/<signal>``. This module is the only
place keys are spelled; services import the constants. A :class:`Topic` is a publish/subscribe
key, a :class:`QueryTopic` a queryable with request and reply models (errors are answered with
:class:`shared.messages.ErrorReply`), and liveliness tokens live at ``softarm/<arm_id>/alive/<service>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar, get_args

from shared import messages as m
from shared.errors import EtdeepcError

ROOT = "softarm"
DEFAULT_ARM = "arm0"
ALL_KEYS = f"{ROOT}/**"
ServiceName = Literal["router", "plant", "mocap", "solver", "agent", "recorder", "replay", "trainer"]
SERVICES: tuple[ServiceName, ...] = get_args(ServiceName)
CLI = "cli"  # the sessions of the commands that talk to a deployment: an error key, no liveliness token
# Services of which one arm has one at a time, and what a second one would do (solvers may have replicas).
ALONE: dict[str, str] = {"plant": "answer every reset and command too, with its own arm",
                         "agent": "run every episode request too, and both would command the plant",
                         "mocap": "publish every tip pose a second time"}
_ARM_ID = re.compile(r"^[A-Za-z0-9_-]+$")

M = TypeVar("M", bound=m.Message)
Q = TypeVar("Q", bound=m.Message)
R = TypeVar("R", bound=m.Message)


class UnknownKeyError(EtdeepcError):
    """A key expression that no model describes."""

    def __init__(self, key: str) -> None:
        super().__init__(f"{key}: no message model is bound to this key")
        self.key = key


def check_arm_id(arm_id: str) -> str:
    """``arm_id`` if it is one key chunk of letters, digits, '-' or '_'."""
    if not _ARM_ID.match(arm_id):
        raise ValueError(f"arm id {arm_id!r} must be letters, digits, '-' or '_'")
    return arm_id


@dataclass(frozen=True)
class Topic(Generic[M]):
    """A publish/subscribe key ``softarm/<arm_id>/<path>`` carrying ``model``."""

    path: str
    model: type[M]

    def key(self, arm_id: str = DEFAULT_ARM) -> str:
        """The concrete key expression for one arm."""
        return f"{ROOT}/{check_arm_id(arm_id)}/{self.path}"


@dataclass(frozen=True)
class QueryTopic(Generic[Q, R]):
    """A queryable key: ``request`` in, ``reply`` (or an ErrorReply) out."""

    path: str
    request: type[Q]
    reply: type[R]

    def key(self, arm_id: str = DEFAULT_ARM) -> str:
        """The concrete key expression for one arm."""
        return f"{ROOT}/{check_arm_id(arm_id)}/{self.path}"


TIP = Topic("mocap/tip", m.TipPose)
COMMAND = Topic("plant/command", m.ArmCommand)
STATE = Topic("plant/state", m.ArmState)
DECISION = Topic("agent/decision", m.TriggerDecision)
EPISODE = Topic("agent/episode", m.EpisodeSummary)
POLICY_STATUS = Topic("agent/policy", m.PolicyStatus)
POLICY = Topic("trainer/policy", m.PolicyAnnouncement)
PROGRESS = Topic("trainer/progress", m.TrainProgress)
ERRORS: dict[str, Topic[m.ServiceError]] = {name: Topic(f"{name}/error", m.ServiceError) for name in (*SERVICES, CLI)}

RESET = QueryTopic("plant/reset", m.ResetRequest, m.ArmState)
SOLVE = QueryTopic("solver/solve", m.SolveRequest, m.SolveReply)
RUN = QueryTopic("agent/run", m.EpisodeRequest, m.EpisodeSummary)
TRAIN = QueryTopic("trainer/train", m.TrainRequest, m.TrainAccepted)
RECORDER_STATUS = QueryTopic("recorder/status", m.StatusRequest, m.RecorderStatus)

TOPICS: tuple[Topic, ...] = (TIP, COMMAND, STATE, DECISION, EPISODE, POLICY_STATUS, POLICY, PROGRESS,
                             *ERRORS.values())
QUERIES: tuple[QueryTopic, ...] = (RESET, SOLVE, RUN, TRAIN, RECORDER_STATUS)
_BY_PATH: dict[str, Topic] = {topic.path: topic for topic in TOPICS}


def alive_key(service: str, arm_id: str = DEFAULT_ARM) -> str:
    """Liveliness token of a service: ``softarm/<arm_id>/alive/<service>``."""
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r}; one of {', '.join(SERVICES)}")
    return f"{ROOT}/{check_arm_id(arm_id)}/alive/{service}"


def alive_pattern(arm_id: str = DEFAULT_ARM) -> str:
    """Key expression matching every liveliness token of one arm."""
    return f"{ROOT}/{check_arm_id(arm_id)}/alive/*"


def service_of_alive_key(key: str) -> str:
    """The service name of a liveliness key."""
    return key.rsplit("/", 1)[-1]


def split_key(key: str) -> tuple[str, str]:
    """``softarm/<arm_id>/<path>`` -> (arm_id, path); raises :class:`UnknownKeyError` otherwise."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT or not _ARM_ID.match(parts[1]):
        raise UnknownKeyError(key)
    return parts[1], parts[2]


def topic_for_key(key: str) -> Topic:
    """The publish/subscribe topic a concrete key belongs to."""
    _, path = split_key(key)
    try:
        return _BY_PATH[path]
    except KeyError:
        raise UnknownKeyError(key) from None


def model_for_key(key: str) -> type[m.Message]:
    """The message model of a concrete publish/subscribe key (the recorder's channel schema)."""
    return topic_for_key(key).model


def key_matches(pattern: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``pattern`` (``*`` one chunk, ``**`` any number of chunks)."""
    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])
    return match(pattern.split("/"), key.split("/"))
