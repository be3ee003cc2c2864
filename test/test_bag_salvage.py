"""A recording cut off inside its only (or last) mcap chunk: read, and evaluated, up to the cut."""

import json
import struct
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from test_bag_eval import GT_TOPIC, IMAGE_TOPIC, write_bag

from neuroloc_ros import bags
from neuroloc_ros.cli import main
from neuroloc_ros.errors import NeuroLocError

try:
    from compression import zstd  # type: ignore[import-not-found]
except ImportError:
    from backports import zstd

CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc


def records(data: bytes, start: int = 0) -> list[tuple[int, int, int]]:
    """(opcode, offset, end) of the whole records of an mcap byte string from `start`."""
    found, pos = [], start
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > len(data):
            break
        found.append((op, pos, pos + 9 + length))
        pos += 9 + length
    return found


def only_chunk(mcap: bytes) -> tuple[int, bytes]:
    """(offset, uncompressed records) of the one chunk of an uncompressed mcap file."""
    chunks = [(pos, end) for op, pos, end in records(mcap, 8) if op == 0x06]
    assert len(chunks) == 1, "the bag must have one chunk"
    pos, end = chunks[0]
    (name_size,) = struct.unpack_from("<I", mcap, pos + CHUNK_HEAD.size)
    assert name_size == 0, "the bag must be uncompressed"
    return pos, mcap[pos + CHUNK_HEAD.size + 4 + 8 : end]


def with_compression(mcap: bytes, compression: str) -> bytes:
    """The start of an uncompressed one-chunk mcap file up to the end of its chunk, the chunk
    compressed with `compression` (as recorders other than rosbags' writer store it)."""
    pos, inner = only_chunk(mcap)
    packed = {"": bytes, "zstd": zstd.compress, "lz4": lz4.frame.compress}[compression](inner)
    _, _, start, end, size, crc = CHUNK_HEAD.unpack_from(mcap, pos)
    name = compression.encode()
    body = struct.pack("<QQQI", start, end, size, crc) + struct.pack("<I", len(name)) + name
    body += struct.pack("<Q", len(packed)) + packed
    return mcap[:pos] + struct.pack("<BQ", 0x06, len(body)) + body


def image_stamps(inner: bytes, upto: int | None = None) -> list[int]:
    """The bag times of the image messages among the whole records of `inner[:upto]` (channel 1)."""
    data = inner[:upto]
    stamps = []
    for op, pos, _ in records(data):
        if op == 0x05:
            channel, _, log_time = struct.unpack_from("<HIQ", data, pos + 9)
            if channel == 1:
                stamps.append(log_time)
    return stamps


def read_to_the_damage(path: Path, topic: str = IMAGE_TOPIC) -> tuple[list[tuple[int, str, bytes]], str]:
    """The raw messages of `topic` read before the damage, and the damage's line."""
    read = []
    try:
        for item in bags.iter_raw(path, topic):
            read.append(item)
    except NeuroLocError as exc:
        return read, str(exc)
    raise AssertionError(f"{path}: read whole")


def test_one_chunk_bag_cut_is_evaluated_up_to_the_cut(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path / "bag", frames=12, size=(120, 160))  # 690 kB: one chunk
    mcap = bag / "bag.mcap"
    whole = mcap.read_bytes()
    pos, inner = only_chunk(whole)
    cut = pos + CHUNK_HEAD.size + 12 + len(inner) // 2
    mcap.write_bytes(whole[:cut])
    before = image_stamps(inner, len(inner) // 2)
    assert 2 <= len(before) < 12
    out = tmp_path / "out"
    assert main(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1
    assert f"{bag}: bag is corrupt or truncated (mcap file cut off inside a record (the chunk" in captured.err
    assert f"report of the {len(before)} images before it in {out}" in captured.err
    assert f"{len(before)} images in" in captured.out
    report = json.loads((out / "report.json").read_text())
    assert report["meta"]["images"] == len(before)
    assert report["meta"]["damage"].startswith(f"{bag}: bag is corrupt or truncated")
    assert 0 < next(iter(report["methods"].values()))["frames"] <= len(before)
    assert len(np.loadtxt(out / "pred.tum", ndmin=2)) == len(before)


@pytest.mark.parametrize("compression", ["", "zstd", "lz4"])
def test_cut_chunk_yields_its_messages_before_the_cut(tmp_path: Path, compression: str) -> None:
    source = write_bag(tmp_path / "source", frames=12, size=(120, 160))
    full = list(bags.iter_raw(source, IMAGE_TOPIC))
    stamps = [t for t, _, _ in full]
    assert image_stamps(only_chunk((source / "source.mcap").read_bytes())[1]) == stamps
    data = with_compression((source / "source.mcap").read_bytes(), compression)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert bags.bag_topics(cut) == {IMAGE_TOPIC: bags.IMAGE, GT_TOPIC: bags.POSE_STAMPED}
    read, damage = read_to_the_damage(cut)
    assert damage.startswith(
        f"{cut}: bag is corrupt or truncated (mcap file cut off inside a record (the chunk"
    )
    assert "\n" not in damage
    assert 2 <= len(read) < len(full)
    assert read == full[: len(read)]  # the same messages, whole, in order
    if not compression:
        inner = only_chunk((source / "source.mcap").read_bytes())[1]
        assert [t for t, _, _ in read] == image_stamps(inner, len(data) * 2 // 3 - (len(data) - len(inner)))
    poses = bags.read_poses(cut, GT_TOPIC, keep_before_damage=True)
    assert len(poses.stamps_ns) >= len(read)


def test_long_recording_cut_in_its_last_chunk(tmp_path: Path) -> None:
    # 230 kB images: the 1 MB chunks of the mcap writer hold 4 or 5 frames each.
    source = write_bag(tmp_path / "bag", frames=12, size=(240, 320))
    mcap = source / "bag.mcap"
    whole = mcap.read_bytes()
    full = list(bags.iter_raw(source, IMAGE_TOPIC))
    chunks = [(pos, end) for op, pos, end in records(whole, 8) if op == 0x06]
    assert len(chunks) == 3
    last, end = chunks[-1]
    in_earlier = sum(1 for t, _, _ in full if t < struct.unpack_from("<Q", whole, last + 9)[0])
    mcap.write_bytes(whole[: (last + end) // 2])
    read, damage = read_to_the_damage(source)
    assert damage.endswith("its messages before the cut were read))")
    assert in_earlier < len(read) < len(full)
    assert read == full[: len(read)]


def test_cut_in_the_chunk_header_or_an_unknown_compression(tmp_path: Path) -> None:
    source = write_bag(tmp_path / "source", frames=3)
    whole = (source / "source.mcap").read_bytes()
    pos, _ = only_chunk(whole)
    header_cut = tmp_path / "header.mcap"
    header_cut.write_bytes(whole[: pos + 20])
    first_topic = "not a readable ROS 2 bag (mcap file cut off before its first topic"
    with pytest.raises(NeuroLocError) as caught:
        bags.bag_topics(header_cut)
    assert str(caught.value) == f"{header_cut}: {first_topic} (at byte {pos}))"
    data = with_compression(whole, "lz4").replace(b"\x03\x00\x00\x00lz4", b"\x03\x00\x00\x00bz2", 1)
    unknown = tmp_path / "unknown.mcap"
    unknown.write_bytes(data[: len(data) // 2])
    with pytest.raises(NeuroLocError) as caught:
        bags.bag_topics(unknown)
    unread = f"the chunk at byte {pos}, compressed with 'bz2', unknown"
    assert str(caught.value) == f"{unknown}: {first_topic} ({unread}))"


def test_writer_zstd_bag_cut_in_its_chunk(tmp_path: Path) -> None:
    """rosbags' writer with storage compression (zstd chunks), cut in its one chunk."""
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    path = tmp_path / "zbag"
    writer = bags.BagWriter(path)
    assert isinstance(writer._writer, Writer)
    writer._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    rng = np.random.default_rng(0)
    with writer as bag:
        bag.add_topic(IMAGE_TOPIC, bags.IMAGE)
        for i in range(12):
            rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
            bag.write(IMAGE_TOPIC, 1_000 + i, bags.image_msg(rgb, 1_000 + i, "camera"))
    mcap = path / "zbag.mcap"
    whole = mcap.read_bytes()
    assert b"\x04\x00\x00\x00zstd" in whole[:200]
    full = list(bags.iter_raw(path, IMAGE_TOPIC))
    mcap.write_bytes(whole[: len(whole) // 2])
    read, damage = read_to_the_damage(path)
    assert damage.endswith("its messages before the cut were read))")
    assert 2 <= len(read) < 12
    assert read == full[: len(read)]
