"""An agent counts a delivery late from one sample time a batch (agents.runtime)."""

from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.agents.clock import SampleClock
from zenform.agents.runtime import last_sample_before

T = 0.1


@settings(max_examples=300, deadline=None)
@given(
    phase=st.floats(0.0, T, exclude_max=True),
    rate=st.floats(-0.3, 0.3),
    jitter=st.floats(0.0, 0.45),
    sent=st.floats(0.0, 5.0),
    wait=st.floats(0.0, 0.5),
)
def test_late_from_the_last_sample_equals_late_against_the_sample_that_needed_it(
    phase, rate, jitter, sent, wait
):
    clock = SampleClock(2, T, phase, rate, jitter, key=11)
    received = sent + wait
    needed = clock.time(clock.first_after(sent + T / 2))  # the first sample T/2 after sending
    assert (last_sample_before(clock, received) >= sent + T / 2) == (received > needed)


def test_no_sample_before_the_first():
    clock = SampleClock(0, T, phase=0.05)
    assert last_sample_before(clock, 0.01) == float("-inf")
    assert last_sample_before(clock, 0.2) == clock.time(1)
