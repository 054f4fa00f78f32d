"""The errors the server answers with, as exceptions."""

from __future__ import annotations

from typing import Any, Optional


class FormationError(Exception):
    """An error from the server: its HTTP status (0 over the WebSocket),
    and the body's ``code``, ``field`` (the input at fault, when there is
    one) and ``message``."""

    def __init__(self, status: int, code: str, message: str, field: Optional[str] = None):
        self.status = status
        self.code = code
        self.field = field
        self.message = message
        where = f"{field}: " if field and not message.startswith(f"{field}:") else ""
        super().__init__(f"{where}{message} ({code}{f', HTTP {status}' if status else ''})")

    @classmethod
    def from_body(cls, status: int, body: Any) -> "FormationError":
        if isinstance(body, dict) and "code" in body:
            return cls(status, str(body["code"]), str(body.get("message", "")), body.get("field"))
        return cls(status, "http_error", str(body) if body else f"HTTP {status}")


class Disconnected(FormationError):
    """The stream's connection closed before a command was answered."""

    def __init__(self, message: str = "the connection closed"):
        super().__init__(0, "disconnected", message)
