"""Batch messages of one size: a late timer publishes several, a remainder waits for the next
call (or the final one). The middleware keeps a history slot at the largest message it held,
so varying sizes grew the processes under load (docs/measurements.md)."""

from types import SimpleNamespace

from piezo_runtime.batch_publisher import BatchPublisher
from piezo_runtime.fast_loop import SampleRing


class _Writer:
    def __init__(self):
        self.sizes = []

    def publish(self, msg):
        n = getattr(msg, 'voltage_v', getattr(msg, 'position_m', None))
        self.sizes.append(len(n) if hasattr(msg, 'first_sample_index') else 1)


class _Clock:
    def now(self):
        return SimpleNamespace(nanoseconds=0)


def _publisher(per_batch, ring):
    topics = SimpleNamespace(disp_b=_Writer(), cmd_b=_Writer(), state_b=_Writer(),
                             disp=_Writer(), cmd=_Writer(), state=_Writer())
    node = SimpleNamespace(get_clock=_Clock)
    return BatchPublisher(node, topics, ring, 1e-4, per_sample_every=1000,
                          samples_per_batch=per_batch), topics


def test_a_late_call_publishes_whole_batches_and_keeps_the_remainder():
    ring = SampleRing(1 << 14)
    pub, topics = _publisher(100, ring)
    ring.written = 2350                    # the timer came 23.5 periods late
    assert pub.publish() == 2300
    assert topics.state_b.sizes == [100] * 23
    assert topics.cmd_b.sizes == topics.state_b.sizes == topics.disp_b.sizes
    assert pub.publish() == 0              # 50 samples: less than a batch, held
    ring.written = 2420
    assert pub.publish() == 100
    assert topics.state_b.sizes[-1] == 100 and pub.next == 2400


def test_the_final_call_publishes_the_remainder():
    ring = SampleRing(1 << 14)
    pub, topics = _publisher(100, ring)
    ring.written = 1050
    pub.publish()
    assert pub.publish(final=True) == 50
    assert topics.state_b.sizes == [100] * 10 + [50]
    assert pub.published == 1050 and pub.lost == 0


def test_samples_the_ring_overwrote_are_counted_and_the_rest_goes_out_in_batches():
    ring = SampleRing(1 << 10)
    pub, topics = _publisher(100, ring)
    ring.written = 5000                    # the ring holds the last 1023
    pub.publish(final=True)                # counts what was lost
    pub.publish(final=True)                # publishes what is left
    assert pub.lost + pub.published == 5000 and pub.lost >= 5000 - 1023
    assert max(topics.state_b.sizes) <= 100
