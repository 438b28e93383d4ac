"""Every key round-trips through a real router; bad payloads become typed, reported errors."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from services.cli.processes import ProcessGroup
from shared import messages as m
from shared.bus import Bus, BusError
from shared.bus_config import BusConfig
from shared.bus_router import free_endpoint, open_local_router
from shared.codec import MessageError, RemoteError, encoding_of
from shared.topics import ERRORS, QUERIES, TIP, TOPICS, QueryTopic, Topic

EXAMPLES: dict[type[m.Message], m.Message] = {
    m.TipPose: m.TipPose(episode=7, step=3, frame=11, x_mm=1.25, y_mm=-2.5e-3, z_mm=-92.999999999999, fresh=False),
    m.ArmCommand: m.ArmCommand(episode=7, step=3, motor_steps=(1020.0, -500.0, -499.0)),
    m.ArmState: m.ArmState(episode=7, step=3, motor_steps=(1.0, 2.0, 3.0), sim_tip_mm=(0.1, 0.2, -90.3),
                           fk_branch="warm"),
    m.TriggerDecision: m.TriggerDecision(episode=7, step=3, policy="threshold:0.235", proposed=False, solve=True,
                                         reason="horizon", solve_time_s=2.5e-5, solve_error=None, buffer_left=24,
                                         motor_steps=(1.0, 2.0, 3.0), ref_mm=(34.68, 0.0, -83.73), backend="fast"),
    m.EpisodeSummary: m.EpisodeSummary(episode=7, policy="periodic", reference="circle", seed=0, rho=0.5,
                                       clock="lockstep", steps=200, rmse_mm=0.1486, rmse_full_mm=0.42,
                                       trigger_rate=1.0, decision_time_s=0.01, return_=-219.46, solves=200,
                                       solve_failures=0, wall_time_s=0.6),
    m.PolicyStatus: m.PolicyStatus(path="runs/p.zip", accepted=False, active_policy="periodic", reason="no such file"),
    m.PolicyAnnouncement: m.PolicyAnnouncement(job_id="j1", path="runs/p.zip", sha256="0" * 64, algorithm="ppo",
                                               rho=0.5, seed=1, steps=1000),
    m.TrainProgress: m.TrainProgress(job_id="j1", step=500, total_steps=1000, metrics={"return": -180.5}),
    m.ServiceError: m.ServiceError(service="plant", key="softarm/arm0/plant/command", kind="invalid_command",
                                   message="motor_steps: out of range"),
}
REQUESTS: dict[type[m.Message], m.Message] = {
    m.ResetRequest: m.ResetRequest(episode=7, seed=3),
    m.SolveRequest: m.SolveRequest(request_id=1, u_ini_steps=[(0.0, 0.0, 0.0)] * 2, y_ini_mm=[(0.0, 0.0, -93.0)] * 2,
                                   ref_mm=[(1.0, 2.0, -90.0)] * 3),
    m.EpisodeRequest: m.EpisodeRequest(policy="periodic", steps=10),
    m.TrainRequest: m.TrainRequest(algorithm="ppo", rho=1.0, seed=2, steps=2000),
    m.StatusRequest: m.StatusRequest(),
}
REPLIES: dict[type[m.Message], m.Message] = {
    m.ArmState: EXAMPLES[m.ArmState],
    m.SolveReply: m.SolveReply(request_id=1, u_steps=[(1.0, 2.0, 3.0)] * 3, y_mm=[(0.0, 0.0, -93.0)] * 3,
                               active_bounds=0, backend="fast", iterations=0, solve_time_s=2e-5, solver_id="a"),
    m.EpisodeSummary: EXAMPLES[m.EpisodeSummary],
    m.TrainAccepted: m.TrainAccepted(job_id="j1", out_dir="runs/train/j1"),
    m.RecorderStatus: m.RecorderStatus(path="r.mcap", messages=3, per_key={"softarm/arm0/mocap/tip": 3}),
}


def example(topic: Topic) -> m.Message:
    return EXAMPLES[topic.model]


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: t.path)
def test_every_topic_round_trips(bus: Bus, topic: Topic) -> None:
    sub = bus.fifo(topic)
    bus.publisher(topic).put(example(topic))
    assert sub.recv(5) == example(topic)


@pytest.mark.parametrize("topic", QUERIES, ids=lambda t: t.path)
def test_every_query_round_trips(bus: Bus, topic: QueryTopic) -> None:
    server = bus.serve(topic)
    client = bus.client(topic, 5)
    replies = []

    import threading

    def answer() -> None:
        request = server.next(5)
        replies.append(request.message)
        request.reply(REPLIES[topic.reply])

    worker = threading.Thread(target=answer)
    worker.start()
    assert client.call(REQUESTS[topic.request]) == REPLIES[topic.reply]
    worker.join(5)
    assert replies == [REQUESTS[topic.request]]


@pytest.mark.parametrize("topic", TOPICS, ids=lambda t: t.path)
def test_garbage_on_any_key_is_skipped_and_the_next_message_arrives(bus_config, topic: Topic) -> None:
    # The receiver reports the garbage on its own <service>/error key, and every session has a
    # publisher on its own error key: let both be other keys than the one under test.
    receiver_name, sender_name = [name for name in ("router", "plant", "replay") if f"{name}/error" != topic.path][:2]
    with Bus(bus_config, receiver_name) as receiver, Bus(bus_config, sender_name) as sender:
        sub = receiver.fifo(topic)
        # Neither publisher is express, so the two messages keep their order on the link.
        garbage, good = sender.raw_publisher(receiver.key(topic)), sender.publisher(topic, express=False)
        assert garbage.wait_for_subscribers(5) and good.wait_for_subscribers(5)
        garbage.put(b'{"garbage": true}', encoding_of(topic.model))
        good.put(example(topic))
        assert sub.recv(5) == example(topic)
        assert sub.invalid == 1


def test_malformed_and_wrong_typed_payloads_are_reported_not_raised(bus: Bus, bus_config, caplog) -> None:
    from shared.topics import TIP

    errors = bus.fifo(ERRORS["agent"])
    tips = bus.fifo(TIP)
    with Bus(bus_config, "mocap") as sender:
        raw, typed = sender.raw_publisher(bus.key(TIP)), sender.publisher(TIP, express=False)  # same order
        assert raw.wait_for_subscribers(5) and typed.wait_for_subscribers(5)
        raw.put(b"{not json", encoding_of(m.TipPose))
        raw.put(b'{"x_mm": "far", "y_mm": 0, "z_mm": 0}', encoding_of(m.TipPose))
        raw.put(m.ArmCommand(step=0, motor_steps=(0, 0, 0)).model_dump_json().encode(), encoding_of(m.ArmCommand))
        typed.put(EXAMPLES[m.TipPose])
        with caplog.at_level(logging.WARNING, logger="shared.bus"):
            assert tips.recv(5) == EXAMPLES[m.TipPose]  # the three bad ones were skipped
    assert tips.invalid == 3
    reports = [errors.recv(5) for _ in range(3)]
    assert [r.kind for r in reports] == ["invalid_message"] * 3
    assert "ArmCommand" in reports[2].message and "x_mm" in reports[1].message
    assert sum("rejected input" in r.message for r in caplog.records) == 3


def test_malformed_request_gets_a_typed_error_reply(bus: Bus, bus_config) -> None:
    from shared.topics import SOLVE

    server = bus.serve(SOLVE)
    with Bus(bus_config, "agent") as other:
        replies = other.session.get(other.key(SOLVE), payload=b'{"request_id": -4}', timeout=10)
        reply, deadline = None, time.monotonic() + 10
        while reply is None and time.monotonic() < deadline:
            assert server.next(0.1) is None  # the bad request is answered inside next() and not handed out
            reply = replies.try_recv()
    assert reply.err is not None
    error = m.ErrorReply.model_validate_json(reply.err.payload.to_bytes())
    assert error.kind == "invalid_request" and "u_ini_steps" in error.message and error.field == "request_id"


def test_a_handler_failing_after_its_reply_does_not_stop_the_server(bus: Bus, bus_config) -> None:
    import threading

    from services.shell import serve_in_thread
    from shared.topics import RUN

    def handle(request) -> None:
        request.reply(EXAMPLES[m.EpisodeSummary])
        raise ValueError("after the reply")

    stop = threading.Event()
    thread = serve_in_thread(bus.serve(RUN), handle, stop)
    with Bus(bus_config, "plant") as other:
        client = other.client(RUN, 5)
        assert client.wait_for_server(5)
        assert [client.call(m.EpisodeRequest(steps=k)).steps for k in (1, 2)] == [200, 200]
    assert thread.is_alive()
    stop.set()
    thread.join(5)


def test_query_without_server_times_out_and_error_reply_raises(bus: Bus) -> None:
    from shared.topics import RESET

    client = bus.client(RESET, 0.5)
    with pytest.raises(TimeoutError, match="no queryable"):
        client.call(REQUESTS[m.ResetRequest])
    server = bus.serve(RESET)
    threading.Thread(target=lambda: server.next(5).fail("plant", "arm is not homed", "seed")).start()
    with pytest.raises(RemoteError) as info:
        client.call(REQUESTS[m.ResetRequest])
    assert (info.value.reply.kind, info.value.reply.field) == ("plant", "seed")


def test_publisher_rejects_the_wrong_model(bus: Bus) -> None:
    from shared.topics import TIP

    with pytest.raises(TypeError, match="TipPose"):
        bus.publisher(TIP).put(EXAMPLES[m.ArmCommand])


def test_decode_names_the_problem() -> None:
    from shared.codec import decode

    with pytest.raises(MessageError, match="motor_steps"):
        decode(m.ArmCommand, b'{"step": 1, "motor_steps": [1, 2]}', "softarm/arm0/plant/command")


def test_decode_refuses_an_oversized_payload_before_parsing_it() -> None:
    from shared.codec import MAX_PAYLOAD_BYTES, decode

    padded = b'{"step": 1, "motor_steps": [1, 2, 3]}'.ljust(MAX_PAYLOAD_BYTES, b" ")
    assert decode(m.ArmCommand, padded, "softarm/arm0/plant/command").step == 1
    with pytest.raises(MessageError, match=f"{MAX_PAYLOAD_BYTES + 1} bytes exceeds"):
        decode(m.ArmCommand, padded + b" ", "softarm/arm0/plant/command")


def test_liveliness_readiness(bus: Bus, bus_config) -> None:
    with pytest.raises(TimeoutError, match="plant"):
        bus.wait_alive(["plant"], 0.3)
    with Bus(bus_config, "plant") as plant:
        plant.declare_alive()
        bus.wait_alive(["plant"], 5)
        assert "plant" in bus.alive()


def test_alive_sees_a_token_just_declared(bus_config) -> None:
    """What the one-plant-per-arm check relies on. A liveliness query, which it used before, came
    back empty at once in about one of ten tries like these."""
    for _ in range(10):
        with Bus(bus_config, "trainer") as observer, Bus(bus_config, "plant") as plant:
            plant.declare_alive()
            observer.wait_alive(["plant"], 5)
            assert "plant" in observer.alive()


def test_a_client_waits_until_a_queryable_is_known(bus: Bus, bus_config) -> None:
    from shared.topics import RESET

    client = bus.client(RESET, 2.0)
    assert not client.wait_for_server(0.2)
    with Bus(bus_config, "plant") as plant:
        late = threading.Timer(0.3, lambda: plant.serve(RESET))
        late.start()
        assert client.wait_for_server(10)
        late.join()


def _threads_of_a_process_with_one_session(endpoint: str, io_threads: int) -> tuple[int, bool]:
    script = (
        "import os, time\n"
        "from shared.bus import Bus\n"
        "from shared.bus_config import BusConfig\n"
        f"with Bus(BusConfig(connect=[{endpoint!r}], io_threads={io_threads}), 'plant'):\n"
        "    time.sleep(0.3)\n"
        "    print(len(os.listdir('/proc/self/task')), 'ZENOH_RUNTIME' in os.environ)\n")
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60,
                         check=True).stdout.split()
    return int(out[0]), out[1] == "True"


def test_io_threads_size_zenohs_pools_for_the_process_only(endpoint: str) -> None:
    one, left_behind = _threads_of_a_process_with_one_session(endpoint, 1)
    default, _ = _threads_of_a_process_with_one_session(endpoint, 0)
    assert one <= 4 < default  # main thread, Zenoh's one worker, its sender (and a helper), against Zenoh's own pools
    assert not left_behind  # child processes size their own pools


def test_a_local_router_takes_another_port_when_its_free_one_was_taken(monkeypatch) -> None:
    import shared.bus_router

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        picks = iter([busy, free_endpoint()])
        monkeypatch.setattr(shared.bus_router, "free_endpoint", lambda: next(picks))
        router, endpoint = open_local_router()
        with router, Bus(BusConfig(mode="client", connect=[endpoint], multicast_scouting=False), "agent") as bus:
            assert endpoint != busy
            assert "router" in bus.alive()

        monkeypatch.setattr(shared.bus_router, "free_endpoint", lambda: busy)
        with pytest.raises(BusError, match=f"{busy}.*Address already in use"):
            open_local_router(attempts=2)


def test_the_router_service_forwards_a_burst_without_closing_a_link(tmp_path, monkeypatch) -> None:
    """Thousands of express messages through ``services.router`` on one worker (``--io-threads 1``)
    all arrive. (Were Zenoh's transmit work on that one worker too, the router would block pushing
    into a full send queue that only the blocked worker could drain, and close the link after 5 s.)"""
    endpoint, count = free_endpoint(), 5000
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)  # the router must size its own pools
    with ProcessGroup(tmp_path) as group:
        group.start("router", "services.router", ["--listen", endpoint, "--log-level", "WARNING", "--io-threads", "1"])
        config = BusConfig(connect=[endpoint], connect_timeout_s=30)
        with Bus(config, "mocap") as sender, Bus(config, "agent") as receiver:
            poses, received = receiver.fifo(TIP), []
            publisher = sender.publisher(TIP)
            assert publisher.wait_for_subscribers(10)
            for i in range(count):
                publisher.put(m.TipPose(step=i, x_mm=0.0, y_mm=0.0, z_mm=-93.0))
            while len(received) < count and (pose := poses.recv(10)) is not None:
                received.append(pose.step)
        group.check()
        assert received == list(range(count)), f"{len(received)} of {count} arrived:\n{group.log_tail('router')}"


def test_the_router_service_holds_a_publisher_back_for_a_slow_subscriber_and_loses_nothing(tmp_path, monkeypatch):
    """A publisher faster than a subscriber for seconds (a replay at full speed into a recorder):
    the router's send queue to the subscriber fills, the publisher waits, and everything arrives.
    (With the router's link tasks on a single worker, that worker blocked on the full queue it
    alone could drain; after 5 s Zenoh closed the link and about half the messages were lost.)"""
    endpoint, count = free_endpoint(), 3000
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    arrived, done = [], threading.Event()

    def slow(sample) -> None:  # about 1000 messages/s: the recorder's pace under load, scaled down
        time.sleep(0.001)
        arrived.append(sample.payload.to_bytes()[:8])
        if len(arrived) == count:
            done.set()

    with ProcessGroup(tmp_path) as group:
        group.start("router", "services.router", ["--listen", endpoint, "--log-level", "WARNING"])
        config = BusConfig(connect=[endpoint], connect_timeout_s=30)
        with Bus(config, "replay") as sender, Bus(config, "recorder") as receiver:
            subscriber = receiver.session.declare_subscriber("softarm/arm0/test/flood", slow)
            publisher = sender.raw_publisher("softarm/arm0/test/flood")
            assert publisher.wait_for_subscribers(10)
            for i in range(count):  # 2.5 kB each: below the shared-memory size, so every one crosses the router
                publisher.put(f"{i:08d}".encode() + bytes(2500), "application/octet-stream")
            assert done.wait(30), f"{len(arrived)} of {count} arrived:\n{group.log_tail('router')}"
            subscriber.undeclare()
        group.check()
    assert arrived == [f"{i:08d}".encode() for i in range(count)]


@pytest.mark.parametrize("service", ["plant", "agent", "mocap"])
def test_a_second_plant_agent_or_mocap_on_an_arm_is_refused_while_the_first_is_alive(bus_config, service):
    from shared.bus import open_bus
    from shared.bus_session import BusError

    first = open_bus(bus_config, service)
    first.declare_alive()
    try:
        with open_bus(bus_config, service) as second, pytest.raises(
                BusError, match=f"^{service}: another {service} is alive on arm arm0: a second one would"):
            second.declare_alive()
        with open_bus(bus_config.model_copy(update={"arm_id": "arm1"}), service) as elsewhere:
            elsewhere.declare_alive()  # another arm's is welcome
        with open_bus(bus_config, "solver") as one, open_bus(bus_config, "solver") as two:  # replicas are welcome
            one.declare_alive()
            two.declare_alive()
    finally:
        first.close()
    with open_bus(bus_config, service) as after:  # once the first has gone, its place is free
        after.declare_alive()
