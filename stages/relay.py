"""relay: republish one channel under another topic, unchanged.

Useful to put a topic of the session where a flow expects it (an external trajectory where
the map stage reads poses) and as the runner's throughput probe: it does no work of its own.
"""

from __future__ import annotations

from .base import Frame, Input, Output, Param, Stage
from matlens.schemas.topics import COLOR


class Relay(Stage):
    name = "relay"
    version = "1"
    stateless = True
    params = (
        Param("source", str, COLOR, "topic to read"),
        Param("target", str, "/matlens/relay/image_raw", "topic to write"),
        Param("type", str, "sensor_msgs/msg/Image", "message type of both topics"),
    )

    def inputs(self) -> list[Input]:
        return [Input(self.config["source"], trigger=True)]

    def outputs(self) -> dict[str, str]:
        return {self.config["target"]: self.config["type"]}

    def final_topics(self) -> set[str]:
        return set()  # every message is a frame's answer

    def process(self, frame: Frame) -> list[Output]:
        return [Output(self.config["target"], frame.messages[self.config["source"]])]
