"""The shared scene nodes (``visplan_app.viser_adapter``): what a browser's feed sends for a node
it lacks, has as it is, or has with some properties changed, read from the messages it queues."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from viser import _messages as viser_messages

from visplan_app import viser_adapter as adapter


class Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def queue_message(self, message) -> None:
        self.messages.append(message)


def feed_of(owner: str = "7") -> tuple[adapter.SceneFeed, Recorder]:
    recorder = Recorder()
    client = SimpleNamespace(scene=SimpleNamespace(_owner_id=owner), _websock_connection=recorder)
    return adapter.SceneFeed(client), recorder  # type: ignore[arg-type]


def segments(offset: float = 0.0) -> np.ndarray:
    return np.array([[[0.0, 0.0, 0.0], [1.0, offset, 0.0]], [[1.0, offset, 0.0], [2.0, 0.0, 0.5]]])


def kinds(recorder: Recorder) -> list[str]:
    """The type each message goes out as (what the page reads)."""
    return [m.as_serializable_dict([])["type"] for m in recorder.messages]


def test_a_node_is_created_once_then_sent_only_what_changed():
    feed, sent = feed_of()
    feed.put(adapter.line_segments("/layers/t/path", segments(), (10, 20, 30), 0.02))
    assert kinds(sent) == ["LineSegmentsMessage"]
    # Built anew with equal content (a new plan of the same geometry): nothing is sent.
    feed.put(adapter.line_segments("/layers/t/path", segments(), (10, 20, 30), 0.02))
    assert kinds(sent) == ["LineSegmentsMessage"] and feed.counts["unchanged"] == 1
    feed.put(adapter.line_segments("/layers/t/path", segments(0.5), (10, 20, 30), 0.02))
    assert kinds(sent) == ["LineSegmentsMessage", "SceneNodeUpdateMessage"]
    update = sent.messages[-1]
    assert set(update.updates) == {"points"} and update.name == "/layers/t/path"
    assert np.array_equal(update.updates["points"], segments(0.5).astype(np.float32))
    feed.put(adapter.line_segments("/layers/t/path", segments(0.5), (10, 20, 31), 0.03))
    assert set(sent.messages[-1].updates) == {"colors", "thickness"}


def test_every_message_carries_the_browsers_scope_and_the_template_is_never_sent():
    feed_a, sent_a = feed_of("1")
    feed_b, sent_b = feed_of("2")
    node = adapter.mesh("/layers/r/fill", np.zeros((3, 3)), np.array([[0, 1, 2]]), (1, 2, 3), 0.3)
    feed_a.put(node)
    feed_b.put(node)
    assert [m.owner for m in sent_a.messages] == ["1"] and [m.owner for m in sent_b.messages] == ["2"]
    assert sent_a.messages[0] is not node.message and sent_b.messages[0] is not node.message
    assert node.message.owner == "", "the shared template keeps no browser's scope"
    # The arrays are shared by reference, so nobody may change them.
    with pytest.raises(ValueError):
        node.props["vertices"][0, 0] = 1.0


def test_each_copy_goes_out_as_viser_would_send_it_though_its_wire_form_was_built_once():
    feed, sent = feed_of("5")
    node = adapter.line_segments("/layers/t/path", segments(0.2), np.full((2, 2, 3), 9), 0.02)
    feed.put(node)
    feed.put(adapter.line_segments("/layers/t/path", segments(0.7), np.full((2, 2, 3), 9), 0.02))
    create, update = sent.messages
    plain = viser_messages.LineSegmentsMessage(name=node.name, props=node.message.props)
    plain.owner = "5"
    plain_update = viser_messages.SceneNodeUpdateMessage("/layers/t/path", dict(update.updates), owner="5")
    for message, reference in ((create, plain), (update, plain_update)):
        # In a batch that already holds another message's array: the indices move past it.
        ours, theirs = [memoryview(b"x" * 8)], [memoryview(b"x" * 8)]
        assert message.as_serializable_dict(ours) == reference.as_serializable_dict(theirs)
        assert [bytes(b) for b in ours] == [bytes(b) for b in theirs]


def test_visibility_position_and_removal():
    feed, sent = feed_of()
    feed.put(adapter.frame("/layers/v/seg1"), visible=False)
    feed.put(adapter.label("/layers/v/seg1/why", "shadow of crate", (1.0, 2.0, 0.0)))
    assert kinds(sent) == ["FrameMessage", "SetSceneNodeVisibilityMessage", "LabelMessage", "SetPositionMessage"]
    assert sent.messages[1].visible is False and sent.messages[3].position == (1.0, 2.0, 0.0)
    feed.set_visible("/layers/v/seg1", False)
    feed.put(adapter.label("/layers/v/seg1/why", "shadow of crate", (1.0, 2.0, 0.0)))
    assert len(sent.messages) == 4, "nothing changed, nothing sent"
    feed.put(adapter.label("/layers/v/seg1/why", "shadow of box", (1.5, 2.0, 0.0)))
    assert kinds(sent)[4:] == ["SceneNodeUpdateMessage", "SetPositionMessage"]
    feed.put(adapter.frame("/layers/v/seg0"))
    feed.keep_only("/layers/v/", {"/layers/v/seg0"})
    removed = [m.name for m, kind in zip(sent.messages, kinds(sent)) if kind == "RemoveSceneNodeMessage"]
    assert removed == ["/layers/v/seg1/why", "/layers/v/seg1"], "children before their frame"
    assert feed.names("/layers/v/") == ["/layers/v/seg0"]
    # Once removed, the same name is created anew, not updated.
    feed.put(adapter.label("/layers/v/seg1/why", "again", (0.0, 0.0, 0.0)))
    assert kinds(sent)[-1] == "LabelMessage"


def test_a_node_of_another_kind_under_the_same_name_replaces_it():
    feed, sent = feed_of()
    feed.put(adapter.frame("/layers/x/a"))
    feed.put(adapter.point_cloud("/layers/x/a", np.zeros((2, 3)), (1, 1, 1), 0.05))
    assert kinds(sent) == ["FrameMessage", "PointCloudMessage"]


def test_bad_shapes_are_refused_with_the_nodes_name():
    with pytest.raises(ValueError, match="/layers/t/bad"):
        adapter.line_segments("/layers/t/bad", np.zeros((3, 3)), (0, 0, 0), 0.01)
    with pytest.raises(ValueError, match="colours"):
        adapter.line_segments("/layers/t/bad", segments(), np.zeros((5, 3)), 0.01)
