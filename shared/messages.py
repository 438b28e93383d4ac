"""Message contracts of the distributed system: one pydantic model per key of :mod:`shared.topics`.

Payloads are UTF-8 JSON, encoded as ``application/json;<ModelName>`` so recordings open in
Foxglove. Every model is frozen, rejects unknown fields and carries ``version`` (bumped when a
field changes meaning). Units are in the field names: mm, steps (absolute motor positions), s, ns.
Floats survive the JSON round trip bit for bit (shortest repr), which the lockstep run relies on.
"""

from __future__ import annotations

import time
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.limits import MAX_EPISODE_STEPS, MAX_RHO, MAX_TRAIN_STEPS, EpisodeId, Seed, WaitSeconds

Vec3 = tuple[float, float, float]
Reason = Literal["skip", "policy", "empty", "horizon", "failed"]
Clock = Literal["lockstep", "wallclock"]  # as fast as possible, one pose per command; or at a rate
Backend = Literal["fast", "clarabel"]  # the QP backends of shared.deepc


def now_ns() -> int:
    """Wall-clock time stamp, ns since the Unix epoch."""
    return time.time_ns()


class Message(BaseModel):
    """Base of every message: frozen, no extra fields, versioned, time-stamped."""

    model_config = ConfigDict(frozen=True, extra="forbid", serialize_by_alias=True, validate_by_name=True,
                              allow_inf_nan=False)

    version: Literal[1] = Field(1, description="schema version of this message")
    stamp_ns: int = Field(default_factory=now_ns, ge=0, description="creation time, ns since the Unix epoch")


class TipPose(Message):
    """Tip position of the arm (``mocap/tip``), in the arm frame (straight pose at z = -L)."""

    episode: EpisodeId = Field(0, description="episode the pose belongs to (0 when free running)")
    step: int | None = Field(None, ge=-1, description="index of the command it answers; -1 = start pose")
    frame: int = Field(0, ge=0, description="frame counter of the mocap source")
    x_mm: float
    y_mm: float
    z_mm: float
    fresh: bool = Field(True, description="False when the frame was lost and the last one is repeated")
    source: Literal["twin", "natnet"] = "twin"


class ArmCommand(Message):
    """Absolute motor command for the three tendons (``plant/command``)."""

    episode: EpisodeId = 0
    step: int = Field(ge=0, description="index t of the control step")
    motor_steps: Vec3 = Field(description="absolute motor positions u_t, steps")


class ArmState(Message):
    """What the plant applied, and (twin only) the simulated tip measurement (``plant/state``)."""

    episode: EpisodeId = 0
    step: int = Field(ge=-1, description="index of the command applied; -1 = reset")
    motor_steps: Vec3 = Field(description="applied absolute motor positions, steps")
    sim_tip_mm: Vec3 | None = Field(None, description="twin's noisy tip measurement, mm (None on hardware)")
    fresh: bool = True
    fk_branch: str | None = Field(None, description="forward-kinematics branch of the twin")
    clock: Clock = "lockstep"


class ResetRequest(Message):
    """Request to return the plant to its start pose (``plant/reset``)."""

    episode: EpisodeId = 0
    seed: Seed | None = Field(None, description="measurement-noise seed of the episode")
    steps: int | None = Field(None, ge=1, le=MAX_EPISODE_STEPS,
                              description="the episode's length (None: not said); after its last step a silence "
                                          "is the episode's end, not an agent lost mid-episode")


class SolveRequest(Message):
    """One SVD-DeePC instance (``solver/solve``): past window and reference preview."""

    request_id: int = Field(0, ge=0)
    u_ini_steps: list[Vec3] = Field(description="past inputs u_{t-T_ini}..u_{t-1} (T_ini rows), steps")
    y_ini_mm: list[Vec3] = Field(description="past outputs y_{t-T_ini}..y_{t-1} (T_ini rows), mm")
    ref_mm: list[Vec3] = Field(description="reference r_t..r_{t+N-1} (N rows), mm")
    deadline_s: WaitSeconds | None = Field(None, description="how long the caller waits for the reply, s; a replica "
                                           "drops a request that has waited that long in its queue")


class SolveReply(Message):
    """Optimal plan of one solve, with its provenance."""

    request_id: int = Field(0, ge=0)
    u_steps: list[Vec3] = Field(description="planned inputs (N rows, unrounded), steps")
    y_mm: list[Vec3] = Field(description="predicted outputs (N rows), mm")
    active_bounds: int = Field(ge=0, description="bounds active at the optimum, counted as the backend counts them")
    backend: str
    iterations: int = Field(ge=0)
    solve_time_s: float = Field(ge=0, description="wall time of the solve inside the replica, s")
    solver_id: str = Field(description="name of the replica that answered")


ErrorKind = Literal["invalid_request", "input", "solver", "plant", "busy", "cancelled", "internal"]


class ErrorReply(Message):
    """Typed error answer of any queryable (sent with ``reply_err``)."""

    kind: ErrorKind
    field: str | None = Field(None, description="offending field, when one is to blame")
    message: str


class TriggerDecision(Message):
    """What the agent did at one step (``agent/decision``)."""

    episode: EpisodeId = 0
    step: int = Field(ge=0)
    policy: str
    proposed: bool = Field(description="a_t of the policy")
    solve: bool = Field(description="delta_t after the supervisory override")
    reason: Reason
    solve_time_s: float = Field(0.0, ge=0, description="wall time of the solver query, s")
    solve_error: str | None = Field(None, description="why the solve failed or timed out; the buffer was kept")
    buffer_left: int = Field(ge=0)
    motor_steps: Vec3 = Field(description="command u_t applied at this step, steps")
    ref_mm: Vec3 = Field(description="reference r_t, mm")
    backend: str | None = Field(None, description="solver backend of a fresh plan")


class EpisodeRequest(Message):
    """Run one episode (``agent/run``); unset fields take the agent's settings (the policy: the one in use)."""

    policy: str | None = Field(None, description="periodic | threshold:<mm> | <policy file>; the agent keeps "
                               "using it afterwards, as it does a policy the trainer announces")
    reference: str | None = Field(None, description="circle | multistep | file:<path.csv>")
    steps: int | None = Field(None, ge=1, le=MAX_EPISODE_STEPS)
    seed: Seed | None = None
    rho: float | None = Field(None, ge=0, le=MAX_RHO)


class EpisodeSummary(Message):
    """Metrics of a finished episode (``agent/episode``), the keys of ``etdeepc evaluate --json``."""

    episode: EpisodeId = 0
    policy: str
    reference: str
    seed: Seed | None
    rho: float
    clock: Clock
    steps: int = Field(ge=0)
    rmse_mm: float
    rmse_full_mm: float
    trigger_rate: float
    decision_time_s: float
    return_: float = Field(alias="return")
    solves: int = Field(ge=0)
    solve_failures: int = Field(ge=0)
    wall_time_s: float = Field(ge=0)


class PolicyAnnouncement(Message):
    """A finished policy file (``trainer/policy``); agents may switch to it."""

    job_id: str
    path: str = Field(description="policy file (.zip) readable by the agent")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the file's bytes")
    algorithm: str
    rho: float
    seed: Seed
    steps: int = Field(ge=0)


class PolicyStatus(Message):
    """The agent's answer to an announced policy (``agent/policy``)."""

    path: str
    accepted: bool
    active_policy: str = Field(description="name of the policy in use after this decision")
    reason: str | None = None


class TrainRequest(Message):
    """Start a training job (``trainer/train``)."""

    algorithm: str = Field("ppo", description="dqn | a2c | ppo")
    rho: float = Field(0.5, ge=0, le=MAX_RHO)
    seed: Seed = 0
    steps: int = Field(50_000, ge=1, le=MAX_TRAIN_STEPS, description="environment steps")
    remote_solver: bool = Field(False, description="solve DeePC through the solver service")


class TrainAccepted(Message):
    """Reply to a training request: the job runs in the background."""

    job_id: str
    out_dir: str


class TrainProgress(Message):
    """Progress of a training job (``trainer/progress``)."""

    job_id: str
    step: int = Field(ge=0)
    total_steps: int = Field(ge=0)
    done: bool = False
    metrics: dict[str, float] = Field(default_factory=dict)
    error: str | None = None


class StatusRequest(Message):
    """Ask a service for its status."""


class RecorderStatus(Message):
    """What the recorder has written so far (``recorder/status``)."""

    path: str
    messages: int = Field(ge=0)
    per_key: dict[str, int]
    unknown_keys: int = Field(0, ge=0, description="messages on keys that no model describes (not written)")


ReportKind = Literal[
    "invalid_message",  # a payload that is not its key's model
    "invalid_request",  # a query whose payload is not its queryable's request model
    "invalid_command",  # a plant command the actuator cannot take
    "unknown_key",  # the recorder got a key no model is bound to
    "no_tip",  # a plant state the mocap twin makes no tip pose of (no simulated tip, or not a usable one)
    "input", "solver", "internal",  # a refused request, as its error reply's kind (ErrorKind)
]


class ServiceError(Message):
    """A service rejected an input but kept running (``<service>/error``)."""

    service: str
    key: str
    kind: ReportKind
    message: str
