"""GraphClient.call: an idempotent request whose answer is lost is sent again; one that is
not idempotent is not."""

import pytest
from rclpy.experimental import EventsExecutor
from rclpy.task import Future

from piezo_bringup import graph_client
from piezo_bringup.graph_client import GraphClient


class LosesFirstAnswer:
    """A client whose first request is never answered (the DDS race of a new client), the
    next ones at once."""

    srv_name = '/x/compensation/stop_trajectory'

    def __init__(self):
        self.sent, self.dropped = 0, []

    def service_is_ready(self):
        return True

    def call_async(self, req):
        self.sent += 1
        fut = Future()
        if self.sent > 1:
            fut.set_result(f'answer to request {self.sent}')
        return fut

    def remove_pending_request(self, fut):
        self.dropped.append(fut)


def _client(ctx, timeout_s):
    c = object.__new__(GraphClient)          # only what call() uses: no node, no graph
    c.ex, c.service_timeout_s, c.namespace = EventsExecutor(context=ctx), timeout_s, '/x'
    c._stopped, c._interrupt_raised = None, False
    return c


def test_an_idempotent_request_is_sent_again_when_its_answer_is_lost(rclpy_context,
                                                                      monkeypatch):
    monkeypatch.setattr(graph_client, 'RETRY_EVERY_S', 0.2)
    cli = LosesFirstAnswer()
    assert _client(rclpy_context, 5.0).call(cli, 'stop', idempotent=True) == \
        'answer to request 2'
    assert cli.sent == 2 and len(cli.dropped) == 1


def test_a_request_that_is_not_idempotent_is_sent_once(rclpy_context, monkeypatch):
    monkeypatch.setattr(graph_client, 'RETRY_EVERY_S', 0.2)
    cli = LosesFirstAnswer()
    with pytest.raises(TimeoutError, match='no answer from /x/compensation/stop_trajectory'):
        _client(rclpy_context, 1.0).call(cli, 'start')
    assert cli.sent == 1
