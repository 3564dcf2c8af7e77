"""``affcorrs stream``: ROS 2 bags in and out, no ROS install (``rosbags``: rosbag2 sqlite3 or
MCAP). :mod:`~affcorrs.stream.messages` (ROS messages as numpy), :mod:`~affcorrs.stream.bag`
(reading, colour-depth pairing, writing), :mod:`~affcorrs.stream.run` (the driver, resumable).
"""

from __future__ import annotations

from .bag import BagIndex, Topics, index_bag
from .run import StreamSettings, StreamSummary, output_topics, stream_bag

__all__ = ["BagIndex", "StreamSettings", "StreamSummary", "Topics", "index_bag", "output_topics", "stream_bag"]
