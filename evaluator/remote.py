"""Flying with a policy service (`quadnav serve`): every action asked over Zenoh.

`evaluator --policy-service ENDPOINT` flies the test protocol with a `ServicePilot` in each
worker. It sends each flight as one stream, one new frame per step (the service keeps the
stack), so what it checks is the whole path a flight stack of your own would use.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import Any

import numpy as np

from common.protocol import routes, wire
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

ANSWER_TIMEOUT_S = 10.0
"""How long one request may wait for its answer before the flight fails."""
CONNECT_TIMEOUT_S = 30.0
"""How long to wait for the service at start."""


class ServicePilot:
    """An `evaluator.policy.Pilot` whose actions come from the service at `endpoint`."""

    def __init__(self, endpoint: str, namespace: str = routes.DEFAULT_NAMESPACE) -> None:
        self.ns = routes.check_namespace(namespace)
        self.transport = ZenohTransport.open(make_zenoh_config(connect=[endpoint]))
        self.endpoint = endpoint
        self._stream_prefix = uuid.uuid4().hex[:12]
        self._stream = ""

    def card(self) -> dict[str, Any]:
        """The service's policy card (waits up to `CONNECT_TIMEOUT_S` for the service)."""
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        key = routes.POLICY_INFO.key(self.ns)
        while time.monotonic() < deadline:
            payload = self.transport.query(key, timeout=1.0)
            if payload is not None:
                return json.loads(wire.decode_policy_info(payload).card)
            time.sleep(0.2)
        raise ConnectionError(f"no policy service answered on {key} at {self.endpoint}")

    def act(self, obs: np.ndarray, navigator_turn_deg: float, flight_state: np.ndarray,
            new_flight: bool) -> int:
        """Send the newest frame of `obs` and the flight state on this flight's stream; the
        service's action."""
        if new_flight:
            self._stream = f"{self._stream_prefix}-{uuid.uuid4().hex[:8]}"
        reply = self.ask(wire.PolicyRequest(frames=obs[-1:], stream=self._stream,
                                            reset=new_flight, flight_state=flight_state,
                                            navigator_turn_deg=navigator_turn_deg))
        return reply.action

    def ask(self, request: wire.PolicyRequest) -> wire.PolicyReply:
        """The service's reply; `RuntimeError` for no answer or an error answer."""
        payload = self.transport.query(routes.POLICY.key(self.ns), timeout=ANSWER_TIMEOUT_S,
                                       payload=wire.encode(request))
        if payload is None:
            raise RuntimeError(f"the policy service at {self.endpoint} did not answer")
        answer = wire.decode_policy_answer(payload)
        if isinstance(answer, wire.PolicyError):
            raise RuntimeError(f"the policy service refused a request ({answer.reason}): "
                               f"{answer.detail}")
        return answer

    def close(self) -> None:
        self.transport.close()
