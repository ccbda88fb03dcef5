"""ROS 2 message definitions: the ``.msg`` text of every type a feed uses, and :func:`msgdef`,
which concatenates a type with its dependencies the way rosbag2 stores them in an MCAP schema
(the type first, then each dependency once after a line of '=' and "MSG: name").
"""

from __future__ import annotations

_MSG: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "std_msgs/String": "string data\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi\n"
    ),
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v\n",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data\n",
    # Humble and later (texture and mesh_file fields), constants as in the .msg file.
    "visualization_msgs/Marker": (
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n"
        "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n"
        "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n"
        "std_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\n"
        "UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\n"
        "bool mesh_use_embedded_materials\n"
    ),
    "visualization_msgs/MarkerArray": "Marker[] markers\n",
    # The live bus's extra types (services/ros_bridge; docs/ros2.md), not in a feed.
    "sensor_msgs/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    "trajectory_msgs/JointTrajectoryPoint": (
        "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\n"
        "builtin_interfaces/Duration time_from_start\n"
    ),
    "trajectory_msgs/JointTrajectory": "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n",
}
_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}


def definition(name: str) -> str:
    """The ``.msg`` text of one type (``pkg/Type`` or ``pkg/msg/Type``), without its dependencies."""
    return _MSG[name.replace("/msg/", "/")]


def dependencies(type_name: str) -> list[str]:
    """Every type ``type_name`` uses, directly or not, as ``pkg/Type``, each once."""
    root = type_name.replace("/msg/", "/")
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _deps(name):
            if dep not in order and dep != root:
                order.append(dep)
                visit(dep)

    visit(root)
    return order


def _deps(name: str) -> list[str]:
    """The message types a definition uses, resolved to ``pkg/Type``, in field order."""
    pkg = name.split("/")[0]
    out = []
    for line in _MSG[name].splitlines():
        ftype, fname = line.split()[:2]
        if "=" in fname:
            continue  # a constant
        base = ftype.split("[")[0]
        if base in _PRIMITIVES:
            continue
        out.append(base if "/" in base else f"{pkg}/{base}")
    return out


def msgdef(type_name: str) -> str:
    """The concatenated ROS 2 message definition of ``type_name`` (``pkg/msg/Type``) as rosbag2
    writes it into an MCAP schema: the type's own text, then every dependency once."""
    root = type_name.replace("/msg/", "/")
    order = dependencies(root)
    sep = "=" * 80
    parts = [_MSG[root]] + [f"{sep}\nMSG: {dep}\n{_MSG[dep]}" for dep in order]
    return "\n".join(p.rstrip("\n") for p in parts) + "\n"
