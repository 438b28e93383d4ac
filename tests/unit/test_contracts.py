"""Message contracts, the key map, the codec and the bus settings (no transport involved)."""

from __future__ import annotations

import json
from typing import get_args

import numpy as np
import pytest
from pydantic import ValidationError

from shared import messages as m
from shared.bus_config import BusConfig, router_config
from shared.codec import MessageError, decode, encode, encoding_of, json_schema
from shared.topics import (
    ALL_KEYS,
    ERRORS,
    QUERIES,
    SERVICES,
    TOPICS,
    UnknownKeyError,
    alive_key,
    key_matches,
    model_for_key,
    split_key,
    topic_for_key,
)
from shared.trigger.supervisor import Reason


def test_the_wire_reasons_are_the_supervisors():
    assert set(get_args(m.Reason)) == {reason.value for reason in Reason}


def test_every_key_is_bound_to_exactly_one_message_model():
    keys = [t.key() for t in TOPICS] + [q.key() for q in QUERIES]
    assert len(keys) == len(set(keys))
    for topic in TOPICS:
        assert issubclass(topic.model, m.Message)
        assert model_for_key(topic.key("arm7")) is topic.model
        assert topic_for_key(topic.key()) is topic
    assert all(issubclass(q.request, m.Message) and issubclass(q.reply, m.Message) for q in QUERIES)
    assert set(ERRORS) == {*SERVICES, "cli"}


@pytest.mark.parametrize("key", ["softarm/arm0/plant/temperature", "other/arm0/mocap/tip", "softarm/arm 0/mocap/tip",
                                 "softarm/arm0", "softarm/arm0/solver/solve"])
def test_keys_without_a_pubsub_model_are_unknown(key):
    with pytest.raises(UnknownKeyError, match="no message model"):
        model_for_key(key)


def test_key_helpers():
    assert split_key("softarm/arm3/mocap/tip") == ("arm3", "mocap/tip")
    assert alive_key("solver") == "softarm/arm0/alive/solver"
    with pytest.raises(ValueError, match="unknown service 'toaster'"):
        alive_key("toaster")
    assert key_matches(ALL_KEYS, "softarm/arm0/mocap/tip")
    assert key_matches("softarm/*/mocap/**", "softarm/arm1/mocap/tip")
    assert not key_matches("softarm/*/mocap/**", "softarm/arm1/plant/state")
    assert key_matches("softarm/arm0/**", "softarm/arm0")
    assert not key_matches("softarm/*", "softarm/arm0/mocap/tip")


@pytest.mark.parametrize("model", sorted({t.model for t in TOPICS} | {q.request for q in QUERIES}
                                          | {q.reply for q in QUERIES} | {m.ErrorReply}, key=lambda c: c.__name__))
def test_every_model_has_a_json_schema_and_a_version(model):
    schema = json.loads(json_schema(model))
    assert schema["type"] == "object" and "version" in schema["properties"]
    assert encoding_of(model) == f"application/json;{model.__name__}"
    assert model.model_config["frozen"] and model.model_config["extra"] == "forbid"


def test_units_are_in_the_field_names():
    assert {"x_mm", "y_mm", "z_mm"} <= set(m.TipPose.model_fields)
    assert "motor_steps" in m.ArmCommand.model_fields and "stamp_ns" in m.Message.model_fields
    assert {"u_ini_steps", "y_ini_mm", "ref_mm"} <= set(m.SolveRequest.model_fields)


def test_floats_survive_the_wire_bit_for_bit():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(size=(300, 3)) * scale for scale in (1e-9, 1.0, 93.0, 1e7)])
    request = m.SolveRequest(u_ini_steps=values.tolist(), y_ini_mm=values[:5].tolist(), ref_mm=values[:2].tolist())
    back = decode(m.SolveRequest, encode(request), "k")
    assert np.array_equal(np.asarray(back.u_ini_steps), values)


def test_a_non_finite_number_never_goes_out():
    with pytest.raises(ValidationError, match="finite"):
        m.TipPose(x_mm=float("nan"), y_mm=0.0, z_mm=-93.0)
    with pytest.raises(ValidationError, match="finite"):
        m.ArmCommand(step=0, motor_steps=(0.0, float("inf"), 0.0))


def test_summary_uses_the_evaluate_key_return():
    summary = m.EpisodeSummary(policy="periodic", reference="circle", seed=0, rho=0.5, clock="lockstep", steps=1,
                               rmse_mm=0.1, rmse_full_mm=0.2, trigger_rate=1.0, decision_time_s=0.0, return_=-1.5,
                               solves=1, solve_failures=0, wall_time_s=0.1)
    assert json.loads(encode(summary))["return"] == -1.5
    assert decode(m.EpisodeSummary, encode(summary), "k") == summary


@pytest.mark.parametrize(("payload", "encoding", "match"), [
    (b"\xff\xfe", None, "invalid TipPose"),
    (b"[]", None, "invalid TipPose"),
    (b'{"x_mm": 1, "y_mm": 2, "z_mm": 3, "colour": "red"}', None, "colour"),
    (b'{"x_mm": 1, "y_mm": 2, "z_mm": 3}', "application/json;ArmCommand", "payload is a ArmCommand"),
    (b'{"x_mm": 1, "y_mm": 2, "z_mm": 3, "version": 2}', None, "version"),
    (b'{"x_mm": NaN, "y_mm": 2, "z_mm": 3}', None, "x_mm: Input should be a finite number"),
    (b'{"x_mm": 1, "y_mm": 1e999, "z_mm": 3}', None, "y_mm: Input should be a finite number"),
])
def test_bad_payloads_raise_message_error(payload, encoding, match):
    with pytest.raises(MessageError, match=match):
        decode(m.TipPose, payload, "softarm/arm0/mocap/tip", encoding)


@pytest.mark.parametrize("seed", [b"-1", b"9223372036854775808", b"1" + b"0" * 400])
@pytest.mark.parametrize("model", [m.ResetRequest, m.EpisodeRequest, m.TrainRequest])
def test_a_seed_below_0_or_beyond_64_bits_is_an_invalid_request(model, seed):
    """Refused as a request naming the field, not a numpy error inside the plant's handler, nor a
    401-digit number sent on to every reader of the episode's messages."""
    with pytest.raises(MessageError, match="seed"):
        decode(model, b'{"seed": ' + seed + b"}", "softarm/arm0/request", None)


def test_episode_ids_fit_64_bits():
    assert decode(m.ResetRequest, b'{"episode": 9223372036854775807}', "softarm/arm0/plant/reset", None).episode
    with pytest.raises(MessageError, match="episode"):
        decode(m.ResetRequest, b'{"episode": 9223372036854775808}', "softarm/arm0/plant/reset", None)


def test_bus_config_defaults_to_a_client_without_multicast():
    entries = BusConfig().zenoh_entries()
    assert json.loads(entries["mode"]) == "client"
    assert json.loads(entries["scouting/multicast/enabled"]) is False
    assert json.loads(entries["connect/endpoints"]) == ["tcp/127.0.0.1:7447"]
    assert json.loads(entries["connect/timeout_ms"]) == 10000
    assert json.loads(entries["transport/shared_memory/enabled"]) is False  # every message crosses its link


def test_a_router_does_not_dial_the_client_default():
    entries = router_config(["tcp/127.0.0.1:9000"]).zenoh_entries()
    assert json.loads(entries["mode"]) == "router" and "connect/endpoints" not in entries
    assert json.loads(entries["listen/endpoints"]) == ["tcp/127.0.0.1:9000"]


def test_with_a_config_file_only_explicit_options_override_it(tmp_path):
    config = BusConfig(zenoh_config=tmp_path / "c.json5", connect=["tcp/router:7447"])
    assert set(config.zenoh_entries()) == {"connect/endpoints"}  # the file's connect timeout stays
    assert config.bus_config().model_fields_set == {"zenoh_config", "connect"}
    timeout = BusConfig(zenoh_config=tmp_path / "c.json5", connect_timeout_s=3).zenoh_entries()
    assert timeout == {"connect/timeout_ms": "3000"}


def test_io_threads_hand_zenohs_runtimes_but_sending_to_one_pool():
    assert BusConfig().runtime_spec() is None  # the library default: Zenoh's own pools
    spec = BusConfig(io_threads=1).runtime_spec()
    assert spec is not None and "app: (worker_threads: 1)" in spec
    assert all(f"{name}: (handover: app)" in spec for name in ("rx", "acc", "net"))
    assert "tx" not in spec  # sending keeps its own pool (see the router burst test)
    assert "worker_threads: 3" in BusConfig(io_threads=3).runtime_spec()
    assert BusConfig(io_threads=0).runtime_spec() is None
    with pytest.raises(ValueError, match="io_threads"):
        BusConfig(io_threads=-1)


def test_arm_id_must_be_one_key_chunk():
    with pytest.raises(ValueError, match="arm id 'arm/0' must be letters"):
        BusConfig(arm_id="arm/0")


def test_the_router_service_listens_on_loopback_unless_told_otherwise():
    """It has no access control, and in the hw profile a plant/command moves the arm."""
    from services.router.service import RouterSettings

    assert RouterSettings().listen == ["tcp/127.0.0.1:7447"]
