"""The review server's Range parsing never raises, whatever a client sends (issue 44)."""

from hypothesis import given, settings, strategies as st

from vtfset.qa.server import byte_range


@settings(max_examples=400, deadline=None)
@given(st.text(max_size=60), st.integers(0, 10**6))
def test_any_header_gives_a_range_inside_the_file_or_none_or_unsatisfiable(tail, size):
    for header in (tail, "bytes=" + tail):
        got = byte_range(header, size)
        assert got is None or got == () or (0 <= got[0] <= got[1] < size)


def test_rfc_9110_cases():
    assert byte_range("bytes=5-1", 50) is None  # invalid: ignored, the whole file
    assert byte_range("bytes=" + "9" * 5000 + "-", 50) == ()  # starts past the end
    assert byte_range("bytes=0-" + "9" * 5000, 50) == (0, 49)  # the end is clamped
    assert byte_range("bytes=-5", 50) == (45, 49) and byte_range("bytes=\u0663-5", 50) is None
