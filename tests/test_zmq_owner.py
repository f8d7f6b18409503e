"""The ZeroMQ socket owners (common/net): a context given is left to its owner, one made here is
terminated on close, once; closing twice is harmless. In-process sockets only (no ports)."""

from __future__ import annotations

import pytest
import zmq

from common.net.status import StatusResponder
from common.net.transport import CpmPublisher, CpmSubscriber, ZmqOwner

MAKERS = {
    "publisher": lambda ctx: CpmPublisher("inproc://owner-pub", context=ctx),
    "status": lambda ctx: StatusResponder("inproc://owner-status", lambda: {}, context=ctx),
    "subscriber": lambda ctx: CpmSubscriber("inproc://owner-sub", context=ctx),
}


@pytest.mark.parametrize("kind", list(MAKERS))
def test_an_owner_leaves_a_given_context_to_its_owner(kind):
    given = zmq.Context()
    try:
        owner = MAKERS[kind](given)
        assert isinstance(owner, ZmqOwner)
        owner.close()
        owner.close()
        assert not given.closed
    finally:
        given.term()


@pytest.mark.parametrize("kind", list(MAKERS))
def test_an_owner_terminates_the_context_it_made_once(kind):
    owner = MAKERS[kind](None)
    ctx = owner._ctx
    assert owner._own_ctx and not ctx.closed
    owner.close()
    assert ctx.closed and not owner._own_ctx
    owner.close()  # nothing left to close or terminate
