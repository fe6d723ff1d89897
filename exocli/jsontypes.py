"""The JSON-shaped records exo passes around, as types for annotations: a JSON value (what
the runtime's protocol sends, what the stages return and the CLI prints as JSON) and a
logged event (supervisor, planner, controller; stored in session files)."""

from __future__ import annotations

from typing import TypeAlias, TypedDict

#: A JSON value as :func:`json.loads` gives it.
JSON: TypeAlias = "str | int | float | bool | None | list[JSON] | dict[str, JSON]"


class Event(TypedDict):
    """One logged event of the supervisor, the planner or the controller.

    ``t`` (s, session time), ``kind`` (e.g. ``overspeed``, ``band_return``,
    ``planner_refused``), ``joint`` (its name, None for the whole robot), ``detail`` (what
    happened, for a person).
    """

    t: float
    kind: str
    joint: str | None
    detail: str
