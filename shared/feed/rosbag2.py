"""rosbag2 conventions: bag folders, and the QoS profiles ``ros2 bag play`` replays with.

Why. ``ros2 bag record`` does not write a bare MCAP file: it writes a folder holding
``metadata.yaml`` and one or more storage files (``<name>_0.mcap``, ``<name>_1.mcap`` after a
split, or ``<name>_0.db3`` with the older sqlite3 storage). A recording made through the Azure
Kinect ROS driver arrives as such a folder, so the reader takes one (:func:`bag_files`) as well
as a bare file. sqlite3 storage is refused with the way out (``ros2 bag convert`` to MCAP):
its messages are the same CDR, but it stores no message definitions and no chunk CRCs, the two
things the reader's verification stands on.

And the other way: ``ros2 bag play`` offers each topic with the QoS the recording says its
publishers offered, read from the MCAP channel metadata ``offered_qos_profiles`` (a YAML list,
one profile per publisher). Without it every topic is replayed volatile, and ``/tf_static``,
which tf listeners subscribe to as transient_local, never reaches a listener that starts after
the single message went by: no camera pose. :func:`offered_qos_profiles` writes the profile
rosbag2 itself records for each feed topic, in the integer form that Humble writes and that
every later rosbag2 still reads (it detects integers and names alike).
"""

from __future__ import annotations

import os
from pathlib import Path

from handover.shared.feed.contract import TF_STATIC_TOPIC, FeedError

METADATA_FILE = "metadata.yaml"
"""A rosbag2 folder's description of itself."""

# rmw's enum values (rmw/types.h), as rosbag2 writes them in version <= 8 metadata.
_KEEP_LAST, _RELIABLE, _TRANSIENT_LOCAL, _VOLATILE, _AUTOMATIC = 1, 1, 1, 2, 1
_INFINITE = "{sec: 9223372036, nsec: 854775807}"
"""RMW_DURATION_INFINITE as rosbag2 records it (deadline, lifespan, lease duration)."""


def offered_qos_profiles(topic: str) -> str:
    """The ``offered_qos_profiles`` YAML of one feed topic: reliable, keep-last, and
    transient_local (latched) for ``/tf_static``, volatile for the rest, as a static transform
    publisher and the Azure Kinect ROS driver offer them."""
    durability, depth = (_TRANSIENT_LOCAL, 1) if topic == TF_STATIC_TOPIC else (_VOLATILE, 10)
    return (
        f"- history: {_KEEP_LAST}\n"
        f"  depth: {depth}\n"
        f"  reliability: {_RELIABLE}\n"
        f"  durability: {durability}\n"
        f"  deadline: {_INFINITE}\n"
        f"  lifespan: {_INFINITE}\n"
        f"  liveliness: {_AUTOMATIC}\n"
        f"  liveliness_lease_duration: {_INFINITE}\n"
        f"  avoid_ros_namespace_conventions: false\n"
    )


def is_bag_folder(path: str | os.PathLike) -> bool:
    return Path(path).is_dir()


def bag_files(folder: str | os.PathLike) -> list[Path]:
    """The MCAP files of a rosbag2 folder, in recording order, from its ``metadata.yaml``.
    Raises :class:`FeedError` naming the file and the reason: no metadata, sqlite3 storage
    (convert it), file-compressed bags, a listed file that is missing."""
    import yaml

    folder = Path(folder)
    meta_path = folder / METADATA_FILE
    if not meta_path.is_file():
        found = sorted(p.name for p in folder.iterdir() if p.suffix in (".mcap", ".db3"))[:3]
        hint = f" (it holds {', '.join(found)}: open a file directly)" if found else ""
        raise FeedError(folder, None, f"a folder without {METADATA_FILE} is not a rosbag2 bag{hint}")
    try:
        doc = yaml.safe_load(meta_path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise FeedError(meta_path, None, f"unreadable ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise FeedError(meta_path, None, "no rosbag2_bagfile_information mapping: not a rosbag2 metadata file")
    storage = str(info.get("storage_identifier", ""))
    names = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or [] if isinstance(f, dict)]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise FeedError(meta_path, None, "lists no storage files (relative_file_paths)")
    if storage == "sqlite3" or any(n.endswith(".db3") for n in names):
        raise FeedError(
            folder / names[0], None,
            "sqlite3 bag storage is not read (no message definitions, no checksums); convert it to MCAP: "
            "ros2 bag convert -i BAG -o out.yaml, with out.yaml holding "
            "'output_bags: [{uri: BAG_mcap, storage_id: mcap}]'",
        )
    if storage not in ("mcap", ""):
        raise FeedError(meta_path, None, f"storage {storage!r} is not read; expected mcap")
    if info.get("compression_mode") == "FILE" or any(not n.endswith(".mcap") for n in names):
        raise FeedError(
            folder / names[0], None,
            "file-compressed bag storage is not read; decompress it (ros2 bag convert) or record with MCAP chunk compression",
        )
    files = []
    for n in names:
        p = folder / n
        if not p.is_file():
            raise FeedError(p, None, f"listed in {METADATA_FILE} but missing")
        files.append(p)
    return files
