"""Read a run's ``telemetry.mcap`` back: each topic's message count, and the joint demand.

    python docs/examples/read_recording.py out/sim/telemetry.mcap

The ROS 2 messages are CDR; `mcap-ros2-support`'s decoder (or Foxglove, PlotJuggler) reads
them too. A file whose run died is read up to where it was cut.
"""

import sys
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from servo.record.telemetry import read_messages


def main(path: Path) -> None:
    messages, complete = read_messages(path)
    counts = Counter(topic for topic, _, _, _ in messages)
    print(f"{path}: {'complete' if complete else 'cut short'}, {len(messages)} messages")
    for topic, n in sorted(counts.items()):
        print(f"  {topic:<28}{n:>8}")
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=["/joints/demand"]):
            print(f"first /joints/demand: {list(msg.name)} = "
                  f"{[round(p, 4) for p in msg.position]}")
            break


if __name__ == "__main__":
    main(Path(sys.argv[1]))
