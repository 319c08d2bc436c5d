"""Access control of the secure profile: Zenoh ``access_control`` objects granting each role its keys.

Roles are certificate common names (mTLS): ``policy`` may command, ``robot`` may send state and read the
safe command, ``monitor`` may read telemetry; the robot driver's own ACL lets only the sidecar put on
``cmd/safe``. Default deny.
"""

from __future__ import annotations

from .config import ServiceConfig
from .keys import Keys

__all__ = ["access_control", "driver_access_control"]

_Rule = tuple[str, list[str], list[str]]  # (flow, messages, key suffixes under safety/<robot>/)

# every authenticated role may see whether the sidecar is alive
_SEE_SIDECAR: list[_Rule] = [
    ("ingress", ["liveliness_query", "declare_liveliness_subscriber"], ["alive/sidecar"]),
    ("egress", ["liveliness_token", "reply"], ["alive/sidecar"]),
]
_ROLE_RULES: dict[str, list[_Rule]] = {
    # as seen by the sidecar: ingress = from that peer, egress = to it
    "policy": [
        ("ingress", ["put"], ["cmd/raw"]),
        ("ingress", ["query"], ["filter", "design", "status"]),
        ("ingress", ["liveliness_token"], ["alive/policy/**"]),
        ("ingress", ["declare_subscriber"], ["status"]),
        ("egress", ["declare_subscriber"], ["cmd/raw"]),
        ("egress", ["declare_queryable", "reply"], ["filter", "design", "status"]),
        ("egress", ["put"], ["status"]),
        ("egress", ["declare_liveliness_subscriber"], ["alive/policy/**"]),
        *_SEE_SIDECAR,
    ],
    "robot": [
        ("ingress", ["put"], ["state"]),
        ("ingress", ["liveliness_token"], ["alive/robot/**"]),
        ("egress", ["declare_liveliness_subscriber"], ["alive/robot/**"]),
        ("ingress", ["declare_subscriber"], ["cmd/safe", "status"]),
        ("ingress", ["query"], ["design", "status"]),
        ("egress", ["declare_subscriber"], ["state"]),
        ("egress", ["put"], ["cmd/safe", "status"]),
        ("egress", ["declare_queryable", "reply"], ["design", "status"]),
        *_SEE_SIDECAR,
    ],
    "monitor": [
        ("ingress", ["declare_subscriber"], ["status"]),
        ("ingress", ["query"], ["design", "status"]),
        ("egress", ["put"], ["status"]),
        ("egress", ["declare_queryable", "reply"], ["design", "status"]),
        *_SEE_SIDECAR,
    ],
    # as seen by the robot driver: only the sidecar may put on cmd/safe
    "sidecar": [
        ("ingress", ["put"], ["cmd/safe"]),
        ("ingress", ["declare_subscriber"], ["state"]),
        ("egress", ["put"], ["state"]),
        ("egress", ["liveliness_token"], ["alive/robot/**"]),
        ("ingress", ["declare_liveliness_subscriber"], ["alive/robot/**"]),
        ("egress", ["declare_subscriber"], ["cmd/safe"]),
        ("ingress", ["liveliness_token", "reply"], ["alive/sidecar"]),
        ("egress", ["liveliness_query", "declare_liveliness_subscriber"], ["alive/sidecar"]),
        ("ingress", ["declare_queryable", "reply"], ["design", "status"]),
        ("egress", ["query"], ["design", "status"]),
    ],
}


def _access_control(robot: str, identities: dict[str, list[str]]) -> dict:
    """A default-deny Zenoh ``access_control`` granting each role's rules to its certificate common names."""
    prefix = Keys(robot).prefix
    rules, subjects, policies = [], [], []
    for role, names in identities.items():
        if not names:
            continue
        rule_ids = []
        for i, (flow, messages, suffixes) in enumerate(_ROLE_RULES[role]):
            rule_ids.append(f"{role}_{i}")
            rules.append(
                {
                    "id": rule_ids[-1],
                    "permission": "allow",
                    "flows": [flow],
                    "messages": messages,
                    "key_exprs": [f"{prefix}/{s}" for s in suffixes],
                }
            )
        subjects.append({"id": role, "cert_common_names": list(names)})
        policies.append({"id": f"{role}_policy", "rules": rule_ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def access_control(service: ServiceConfig) -> dict:
    """The sidecar's ACL: only ``policy_identities`` may put on ``cmd/raw``, query ``filter`` and hold
    ``alive/policy/**``; only ``robot_identities`` may put on ``state`` and subscribe to ``cmd/safe``;
    ``monitor_identities`` may read ``status``/``design``; nobody may put on ``cmd/safe``."""
    return _access_control(
        service.robot,
        {
            "policy": service.policy_identities,
            "robot": service.robot_identities,
            "monitor": service.monitor_identities,
        },
    )


def driver_access_control(robot: str, sidecar_identities: list[str]) -> dict:
    """The robot driver's own ACL: only ``sidecar_identities`` may put on ``cmd/safe`` (and see its state)."""
    return _access_control(robot, {"sidecar": sidecar_identities})
