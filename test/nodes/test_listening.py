"""Listeners: a publisher's matched subscribers, from its matched events, without asking rmw."""
from __future__ import annotations

from conftest import spin_until
from rclpy.event_handler import UnsupportedEventTypeError
from rclpy.node import Node
from std_msgs.msg import String

from polsun_common.listening import listened


def test_listeners_follow_subscribers_coming_and_going(ros_context, executor):
    talker = Node("listening_talker", context=ros_context)
    hearer = Node("listening_hearer", context=ros_context)
    for node in (talker, hearer):
        executor.add_node(node)
    publisher, listeners = listened(talker.create_publisher, String, "listening_topic", 10)
    assert not listeners
    first = hearer.create_subscription(String, "listening_topic", lambda _: None, 10)
    second = hearer.create_subscription(String, "listening_topic", lambda _: None, 10)
    assert spin_until(executor, lambda: listeners.count == 2)
    assert listeners and publisher.get_subscription_count() == 2
    hearer.destroy_subscription(first)
    assert spin_until(executor, lambda: listeners.count == 1)
    hearer.destroy_subscription(second)
    assert spin_until(executor, lambda: not listeners)
    assert publisher.get_subscription_count() == 0


class _NoMatchedEvent:
    """A publisher factory whose rmw has no matched event, as rclpy reports it."""

    def __init__(self) -> None:
        self.subscribers = 0

    def __call__(self, *args, event_callbacks=None):
        if event_callbacks is not None:
            raise UnsupportedEventTypeError("matched")
        return self

    def get_subscription_count(self) -> int:
        return self.subscribers


def test_without_the_matched_event_the_publisher_is_asked_each_time():
    fake = _NoMatchedEvent()
    publisher, listeners = listened(fake, String, "t", 10)
    assert publisher is fake and not listeners
    fake.subscribers = 1
    assert listeners
