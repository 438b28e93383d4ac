"""The floor's payloads are the loop's messages: each decodes as its key's model, with the solver's windows."""

from __future__ import annotations

from services.cli.bench_floor import payloads
from shared.codec import decode
from shared.deepc.config import DeePCConfig
from shared.messages import ArmCommand, SolveReply, SolveRequest, TipPose, TriggerDecision

MODELS = {"tip": TipPose, "request": SolveRequest, "reply": SolveReply, "command": ArmCommand,
          "decision": TriggerDecision}


def test_floor_payloads_are_the_loop_messages():
    sent = payloads()
    assert set(sent) == set(MODELS)
    messages = {name: decode(model, sent[name], name) for name, model in MODELS.items()}
    config = DeePCConfig()
    request, reply = messages["request"], messages["reply"]
    assert len(request.u_ini_steps) == len(request.y_ini_mm) == config.t_ini
    assert len(request.ref_mm) == len(reply.u_steps) == len(reply.y_mm) == config.horizon
    # full-precision floats: a request is a few kB, as the loop's are
    assert 3000 < len(sent["request"]) < 6000 and 2500 < len(sent["reply"]) < 5000
