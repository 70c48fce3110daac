"""The stack's client over a real zenoh link on loopback: how each kind of reply reaches the caller.

A service that answers too late makes zenoh's querier give the caller its own error reply, the
plain text ``Timeout``, not a service's JSON error: the client must raise TimeoutError for it (a
scenario once died of a DecodeError here), and a typed RpcError for any other reply it cannot read.
"""

import time
import uuid

import pytest
import zenoh

from whleaper.net.client import RpcError, StackClient
from whleaper.net.processes import free_port
from whleaper.net.transport import make_config
from whleaper.wire.messages import encode_json, error_reply

pytestmark = pytest.mark.process


@pytest.fixture()
def link():
    """A service session listening on a free loopback port and a client connected to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = zenoh.open(make_config(listen=[endpoint], connect=[]))
    client = StackClient(f"api-{uuid.uuid4().hex[:8]}", connect=[endpoint], listen=[])
    try:
        yield service, client
    finally:
        client.close()
        service.close()


def _serve(service, key: str, handler):
    """A queryable answering each query with ``handler(query)`` (called in zenoh's thread, so it only replies)."""
    return service.declare_queryable(key, handler)


def test_a_service_too_slow_for_the_timeout_raises_timeout_error_not_a_decode_error(link):
    service, client = link
    key = client.keys.mode
    pending = []  # the queries are held, never answered in time
    q = _serve(service, key, pending.append)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        client.call(key, {"stats": True}, timeout_s=0.3)
    waited = time.monotonic() - t0
    assert len(pending) == 1  # the query did reach the service
    assert 0.25 <= waited < 2.0  # zenoh's timeout, not the client's own deadline plus slack
    pending.clear()
    q.undeclare()


def test_a_service_error_is_an_rpc_error_with_its_type_and_a_non_json_error_reply_is_a_transport_error(link):
    service, client = link
    key = client.keys.mode
    replies = iter([encode_json(error_reply(ValueError("speed_m_s: not finite"))), b"link lost", b"[1, 2]"])
    q = _serve(service, key, lambda query: query.reply_err(next(replies)))
    with pytest.raises(RpcError) as typed:
        client.call(key, {}, timeout_s=2.0)
    assert (typed.value.type, typed.value.message) == ("ValueError", "speed_m_s: not finite")
    with pytest.raises(RpcError) as text:
        client.call(key, {}, timeout_s=2.0)
    assert (text.value.type, text.value.message) == ("TransportError", "link lost")
    with pytest.raises(RpcError) as not_object:
        client.call(key, {}, timeout_s=2.0)
    assert not_object.value.type == "TransportError"
    q.undeclare()


def test_an_answer_comes_back_as_its_json_body(link):
    service, client = link
    key = client.keys.mode
    q = _serve(service, key, lambda query: query.reply(key, encode_json({"mode": "DAMP", "ok": True})))
    assert client.call(key, {}, timeout_s=2.0) == {"mode": "DAMP", "ok": True}
    q.undeclare()
