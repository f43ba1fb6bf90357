"""The MCAP trajectory writer's life cycle: closing twice is harmless, a write after the close is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from calib.io.mcapfile import McapTrajectoryWriter


def test_a_closed_writer_refuses_more_estimates_and_the_file_stays_whole(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    writer = McapTrajectoryWriter(path, anchors={"A1": np.array([0.0, 0.0, 2.5])})
    writer.write(1.0, np.array([1.0, 2.0, 0.0]), np.array([0.01, 0.01, 0.04]), tag="T1")
    writer.close()
    writer.close()
    size = path.stat().st_size
    with pytest.raises(ValueError, match="t.mcap: write after close"):
        writer.write(2.0, np.array([1.5, 2.0, 0.0]), tag="T1")
    assert path.stat().st_size == size
    with path.open("rb") as fh:
        reader = make_reader(fh)
        topics = [channel.topic for _, channel, _ in reader.iter_messages()]
        assert reader.get_summary() is not None
    assert writer.messages == 2 and len(topics) == 2
