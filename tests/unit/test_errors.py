"""The project's errors cross process boundaries intact."""

import pickle

import pytest

from shared.codec import MessageError, RemoteError
from shared.errors import InputError
from shared.messages import ErrorReply


@pytest.mark.parametrize("error", [
    InputError("rho", "must be > 0, got -1"),
    MessageError("softarm/arm0/mocap/tip", "TipPose", "x_mm: field required"),
    RemoteError("softarm/arm0/solver/solve", ErrorReply(kind="input", field="ref_mm", message="shape")),
])
def test_errors_pickle_with_message_and_attributes(error):
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is type(error) and str(back) == str(error) and back.__dict__ == error.__dict__
