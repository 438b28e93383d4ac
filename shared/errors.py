"""Typed errors of the core. Every message names the offending field."""


class EtdeepcError(Exception):
    """Base class of every error the core raises on purpose.

    Errors pickle with their message and attributes, whatever their constructor takes, so one
    raised in a worker process reaches the parent intact.
    """

    def __reduce__(self) -> tuple:
        return _rebuild, (type(self), str(self), self.__dict__)


def _rebuild(cls: type[EtdeepcError], text: str, state: dict) -> EtdeepcError:
    error = cls.__new__(cls)
    Exception.__init__(error, text)
    error.__dict__.update(state)
    return error


class InputError(EtdeepcError, ValueError):
    """A caller passed a value of the wrong shape, a non-finite value or one out of range.

    Attributes:
        field: name of the offending argument or file column.
        message: what is wrong with it.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class DatasetError(EtdeepcError):
    """A dataset file is missing, unreadable or inconsistent with its metadata."""


class SolverError(EtdeepcError):
    """The DeePC problem could not be solved (infeasible, numerical failure)."""
