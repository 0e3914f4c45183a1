"""The one family of errors a user can cause: input visplan cannot use.

Every error that bad input can raise (a scenario, a trajectory, a sweep spec, an option, an
edit in the playground, a file that cannot be written) derives from :class:`VisplanError`, so
that a front end catches that one class and shows its message (the command line: one line on
stderr, exit code 2), and anything else, a bug, keeps its traceback.
"""

from __future__ import annotations

import copy
import os
from typing import Any, Self

MAX_ECHO_CHARS = 80
"""Longest piece of an input an error message repeats [characters] (docs/limits.md): a
megabyte-long id is shown by its start and its length, so that an error stays one short line."""


def echo(value: Any) -> str:
    """``value`` as an error message shows it: its ``repr`` (which escapes control characters),
    cut to :data:`MAX_ECHO_CHARS` characters with the full length said when it is longer."""
    text = repr(value)
    if len(text) <= MAX_ECHO_CHARS:
        return text
    whole = len(value) if isinstance(value, (str, bytes)) else len(text)
    return f"{text[:MAX_ECHO_CHARS]}... ({whole} characters)"


def _restore(cls: type[BaseException], args: tuple[Any, ...]) -> BaseException:
    error = cls.__new__(cls)
    error.args = args
    return error


class VisplanError(ValueError):
    """Input that cannot be used: ``message`` says what is wrong with ``field``, in ``path``.

    ``field`` is a path into the input (``pois[0].position``, ``planner.dt``, ``--out``) or
    ``None`` when the message names what it is about itself; ``path`` is the file the input
    came from, when it came from one. ``str(err)`` is ``"field: message"`` (or the message
    alone); :meth:`located` puts the file in front.

    It is a ``ValueError``, so code that caught that before the family existed still does.

    Args:
        message: what is wrong.
        field: what it is wrong with, or ``None``.
        path: the file the input came from, or ``None``.

    Examples:
        >>> import visplan
        >>> err = visplan.VisplanError("must be positive, got -1.0", "standoff", "room.json")
        >>> str(err), err.located()
        ('standoff: must be positive, got -1.0', 'room.json: standoff: must be positive, got -1.0')
        >>> isinstance(visplan.ScenarioError("standoff", "..."), visplan.VisplanError)
        True
    """

    def __init__(self, message: str, field: str | None = None, path: str | os.PathLike[str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field
        self.path = None if path is None else os.fspath(path)

    def __str__(self) -> str:
        return self.message if self.field is None else f"{self.field}: {self.message}"

    def __reduce__(self) -> tuple[Any, ...]:
        # Subclasses take other constructor arguments: rebuild from the state, not the
        # arguments, so the error crosses process boundaries (parallel runs) intact.
        return _restore, (type(self), self.args), self.__dict__

    def with_path(self, path: str | os.PathLike[str]) -> Self:
        """The same error, located in a file.

        Args:
            path: the file the input came from.

        Returns:
            A copy of this error with ``path`` set (this one is left as it was).
        """
        located = copy.copy(self)
        located.path = os.fspath(path)
        return located

    def located(self) -> str:
        """The error on one line, as the command line prints it.

        Returns:
            ``"a.json: start: ..."``: the file (when known and not the field itself), the
            field (when there is one) and the message.
        """
        if self.path is None or self.path == self.field:
            return str(self)
        return f"{self.path}: {self}"
