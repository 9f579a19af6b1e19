"""A WebSocket client's outbox: control first, then frames (oldest dropped), then bulk data."""

from streamer.live.clients import ClientQueue


def drain(queue):
    out = []
    while (item := queue.next_message()) is not None:
        out.append(item[1])
    return out


def test_frames_drop_their_oldest_and_control_comes_first():
    queue = ClientQueue("c", maxlen=3)
    woken = []
    queue.notify = lambda: woken.append(1)
    queue.put_control("hello")
    queue.put_bulk(["basis 0", "basis 1"])
    for i in range(10):
        queue.put_frame(f"frame {i}")
    queue.put_control("state")
    assert drain(queue) == ["hello", "state", "frame 7", "frame 8", "frame 9", "basis 0", "basis 1"]
    assert queue.dropped == 7 and len(woken) == 13


def test_bulk_waits_while_frames_wait():
    queue = ClientQueue("c", maxlen=8)
    queue.put_bulk(["basis 0", "basis 1"])
    queue.put_frame("frame 0")
    assert queue.next_message() == ("frame", "frame 0")
    assert queue.next_message() == ("bulk", "basis 0")
    queue.put_frame("frame 1")
    assert queue.next_message() == ("frame", "frame 1")
    assert queue.next_message() == ("bulk", "basis 1") and queue.next_message() is None


def test_the_latest_state_is_never_lost():
    """A client that stops reading for longer than its control queue holds still gets the current state."""
    queue = ClientQueue("c", maxlen=2, control_maxlen=4)
    queue.put_control("hello")
    queue.put_state("state rate 1.2")
    for i in range(10):
        queue.put_control(f"status {i}")  # a status push a second while the client is stalled
    assert drain(queue) == ["state rate 1.2", "status 7", "status 8", "status 9"]

    queue = ClientQueue("c", maxlen=2, control_maxlen=4)
    queue.put_state("state rate 1.2")
    queue.put_state("state rate 1.1")
    for i in range(10):
        queue.put_control(f"status {i}")
        queue.put_frame(f"frame {i}")
    queue.put_state("state rate 1.0")  # once newer, an older state may go like any other message
    queue.put_control("ack")
    assert drain(queue) == ["status 8", "status 9", "state rate 1.0", "ack", "frame 8", "frame 9"]
    queue = ClientQueue("c", maxlen=2)  # a reader keeping up gets every change, in order
    queue.put_state("a")
    queue.put_state("b")
    assert drain(queue) == ["a", "b"]


def test_next_small_takes_short_control_and_frames_and_leaves_the_rest():
    """What the web thread writes at once: short control messages first, then frames; a long message or bulk data
    stays for the writer, in its place."""
    queue = ClientQueue("c", maxlen=4)
    queue.put_control("x" * 100)          # a long hello
    queue.put_frame(b"frame 0")
    queue.put_bulk(["basis 0"])
    assert queue.next_small(50) is None   # the long control message blocks the lanes behind it
    assert queue.next_message() == ("control", "x" * 100)
    assert queue.next_small(50) == b"frame 0"
    assert queue.next_small(50) is None   # bulk is never taken here
    assert queue.next_message() == ("bulk", "basis 0")
    queue.put_state("state 1")
    queue.put_frame(b"frame 1")
    assert [queue.next_small(50), queue.next_small(50), queue.next_small(50)] == ["state 1", b"frame 1", None]
    queue.put_state("state 2")
    for i in range(70):                   # the latest state survives a full control lane (and next_small clears it)
        queue.put_control(f"status {i}")
    taken = [queue.next_small(50) for _ in range(ClientQueue.CONTROL_MAXLEN)]
    assert taken[0] == "state 2" and queue.next_small(50) is None
