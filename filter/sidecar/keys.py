"""The key expressions of one robot's sidecar, all under ``safety/<robot>/``."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Keys"]


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot's sidecar, all under ``safety/<robot>/``."""

    robot: str

    @property
    def prefix(self) -> str:
        return f"safety/{self.robot}"

    @property
    def filter(self) -> str:
        """Queryable: binary request -> binary reply (or a JSON error reply)."""
        return f"{self.prefix}/filter"

    @property
    def state(self) -> str:
        """Relay input: binary state messages from the robot."""
        return f"{self.prefix}/state"

    @property
    def cmd_raw(self) -> str:
        """Relay input: binary command messages from the policy."""
        return f"{self.prefix}/cmd/raw"

    @property
    def cmd_safe(self) -> str:
        """Relay output: binary reply messages, one per fresh state sample."""
        return f"{self.prefix}/cmd/safe"

    @property
    def status(self) -> str:
        """JSON telemetry, published at the status rate and at once when an alarm is raised."""
        return f"{self.prefix}/status"

    @property
    def design(self) -> str:
        """Queryable: the filter design as JSON."""
        return f"{self.prefix}/design"

    @property
    def sidecar_token(self) -> str:
        """Liveliness token held by the sidecar."""
        return f"{self.prefix}/alive/sidecar"

    def policy_token(self, session_id: str) -> str:
        """Liveliness token held by one policy session (relay): ``…/alive/policy/<session id>``."""
        return f"{self.prefix}/alive/policy/{session_id}"

    def robot_token(self, session_id: str) -> str:
        """Liveliness token held by the robot's session (relay): ``…/alive/robot/<session id>``; the
        sidecar accepts states only from the session of the first such token it sees."""
        return f"{self.prefix}/alive/robot/{session_id}"

    @property
    def robot_tokens(self) -> str:
        """What the sidecar watches to learn the robot's session id."""
        return f"{self.prefix}/alive/robot/**"

    @property
    def policy_tokens(self) -> str:
        """What the sidecar watches: losing the last policy token sends the relay to LQR at once."""
        return f"{self.prefix}/alive/policy/**"
