"""The safety filter as a Zenoh sidecar service, and its clients.

- :mod:`~filter.sidecar.config`: the ``service:`` block (robot key, endpoints, deadline, secure profile);
- :mod:`~filter.sidecar.keys`: the key expressions; :mod:`~filter.sidecar.wire`: the binary wire format;
- :mod:`~filter.sidecar.session`: the loopback-only Zenoh session configuration; :mod:`~filter.sidecar.acl`:
  the secure profile's access control; :mod:`~filter.sidecar.tls`: its certificates;
- :mod:`~filter.sidecar.core`: the sidecar's decisions without a transport; :mod:`~filter.sidecar.service`:
  the sidecar on Zenoh; :mod:`~filter.sidecar.client`: the policy's client and the
  robot's link; :mod:`~filter.sidecar.process`: a sidecar as a subprocess;
- :mod:`~filter.sidecar.ping`, :mod:`~filter.sidecar.soak`: latency and endurance measurements;
  :mod:`~filter.sidecar.cli`: the ``safety-filter`` console script.

It imports the core (:mod:`filter`), never the reverse.
"""

from .client import RobotLink, SafetyFilterClient, SidecarUnavailable
from .config import ServiceConfig, service_config

__all__ = ["RobotLink", "SafetyFilterClient", "ServiceConfig", "SidecarUnavailable", "service_config"]
