"""The field-log contract: default topics, ROS 2 message types and their ``ros2msg`` definitions.

Input (what users record; every topic is remappable with ``--remap OLD:=NEW``):

=================================  ==================================  =====================================
topic                              type                                content
=================================  ==================================  =====================================
``/imu/data_raw``                  ``sensor_msgs/msg/Imu``             gyro rad/s, specific force m/s^2
``/camera/image_raw/compressed``   ``sensor_msgs/msg/CompressedImage``  JPEG or PNG
``/camera/image_raw``              ``sensor_msgs/msg/Image``           mono8, bgr8, rgb8
``/camera/camera_info``            ``sensor_msgs/msg/CameraInfo``      intrinsics, distortion
``/tf_static``                     ``tf2_msgs/msg/TFMessage``          base_link -> imu, base_link -> camera
``/truth/inclinometer``            ``geometry_msgs/msg/Vector3Stamped``  x = roll rad, y = pitch rad (NaN)
``/odom`` (optional)               ``nav_msgs/msg/Odometry``           forward speed for centripetal comp.
=================================  ==================================  =====================================

``header.stamp`` is the sensor time; the MCAP log time is the receive time. Schemas are ``ros2msg``
text in the layout rosbag2 writes (main definition, then each dependency after a line of 80 ``=``
and ``MSG: pkg/msg/Type``); messages are ``cdr`` encoded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TOPIC_IMU = "/imu/data_raw"
TOPIC_IMAGE_COMPRESSED = "/camera/image_raw/compressed"
TOPIC_IMAGE_RAW = "/camera/image_raw"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_TRUTH = "/truth/inclinometer"
TOPIC_ODOM = "/odom"
# exact truth written by the simulator (Vector3Stamped x roll, y pitch, z yaw, rad): vibration-free and with vibration
TOPIC_TRUTH_ATTITUDE = "/truth/attitude"
TOPIC_TRUTH_ATTITUDE_INST = "/truth/attitude_instantaneous"
OUTPUT_PREFIX = "/fieldroll/"
"""Every topic ``fieldroll replay`` writes starts with this (its estimates); a replay does not copy an input's topics
under it."""

FRAME_BASE = "base_link"
FRAME_IMU = "imu_link"
FRAME_CAMERA_OPTICAL = "camera_optical"

TYPE_IMU = "sensor_msgs/msg/Imu"
TYPE_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
TYPE_IMAGE = "sensor_msgs/msg/Image"
TYPE_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TYPE_TF = "tf2_msgs/msg/TFMessage"
TYPE_VECTOR3_STAMPED = "geometry_msgs/msg/Vector3Stamped"
TYPE_ODOMETRY = "nav_msgs/msg/Odometry"
TYPE_DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TYPE_FLOAT64 = "std_msgs/msg/Float64"
TYPE_STRING = "std_msgs/msg/String"


@dataclass(frozen=True, slots=True)
class InputTopics:
    """Topic names of the input contract; each may be remapped."""

    imu: str = TOPIC_IMU
    image_compressed: str = TOPIC_IMAGE_COMPRESSED
    image_raw: str = TOPIC_IMAGE_RAW
    camera_info: str = TOPIC_CAMERA_INFO
    tf_static: str = TOPIC_TF_STATIC
    truth: str = TOPIC_TRUTH
    odom: str = TOPIC_ODOM

    def types(self) -> dict[str, tuple[str, ...]]:
        """Topic -> the message types the contract accepts on it, the contract's own first (the truth topic is read
        by ``evaluate`` only). Either image type on either image topic: replay decodes them alike."""
        images = (TYPE_COMPRESSED_IMAGE, TYPE_IMAGE)
        return {self.imu: (TYPE_IMU,), self.image_compressed: images, self.image_raw: images[::-1],
                self.camera_info: (TYPE_CAMERA_INFO,), self.tf_static: (TYPE_TF,),
                self.truth: (TYPE_VECTOR3_STAMPED,), self.odom: (TYPE_ODOMETRY,)}


_SEP = "=" * 80 + "\n"

_HEADER = """builtin_interfaces/Time stamp
string frame_id
"""
_TIME = """int32 sec
uint32 nanosec
"""
_QUATERNION = """float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
_VECTOR3 = """float64 x
float64 y
float64 z
"""
_POINT = """float64 x
float64 y
float64 z
"""

_DEPS: dict[str, str] = {
    "std_msgs/msg/Header": _HEADER,
    "builtin_interfaces/msg/Time": _TIME,
    "geometry_msgs/msg/Quaternion": _QUATERNION,
    "geometry_msgs/msg/Vector3": _VECTOR3,
    "geometry_msgs/msg/Point": _POINT,
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/msg/Twist": "Vector3  linear\nVector3  angular\n",
    "geometry_msgs/msg/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "sensor_msgs/msg/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "diagnostic_msgs/msg/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n"
    ),
    "diagnostic_msgs/msg/KeyValue": "string key\nstring value\n",
}

_MAIN: dict[str, tuple[str, list[str]]] = {
    TYPE_IMU: (
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time", "geometry_msgs/msg/Quaternion",
         "geometry_msgs/msg/Vector3"],
    ),
    TYPE_COMPRESSED_IMAGE: (
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time"],
    ),
    TYPE_IMAGE: (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time"],
    ),
    TYPE_CAMERA_INFO: (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "RegionOfInterest roi\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time", "sensor_msgs/msg/RegionOfInterest"],
    ),
    TYPE_TF: (
        "geometry_msgs/TransformStamped[] transforms\n",
        ["geometry_msgs/msg/TransformStamped", "std_msgs/msg/Header", "builtin_interfaces/msg/Time",
         "geometry_msgs/msg/Transform", "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Quaternion"],
    ),
    TYPE_VECTOR3_STAMPED: (
        "std_msgs/Header header\nVector3 vector\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time", "geometry_msgs/msg/Vector3"],
    ),
    TYPE_ODOMETRY: (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time", "geometry_msgs/msg/PoseWithCovariance",
         "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
         "geometry_msgs/msg/TwistWithCovariance", "geometry_msgs/msg/Twist", "geometry_msgs/msg/Vector3"],
    ),
    TYPE_DIAGNOSTIC_ARRAY: (
        "std_msgs/Header header\nDiagnosticStatus[] status\n",
        ["std_msgs/msg/Header", "builtin_interfaces/msg/Time", "diagnostic_msgs/msg/DiagnosticStatus",
         "diagnostic_msgs/msg/KeyValue"],
    ),
    TYPE_FLOAT64: ("float64 data\n", []),
    TYPE_STRING: ("string data\n", []),
}


ACCEL_NORM_RANGE_M_S2 = (5.0, 15.0)
"""The median |linear_acceleration| of an IMU log must lie in this range (gravity, 9.81 m/s^2, and a vehicle's own
accelerations); outside it the accelerometer is not in m/s^2 (about 1: in g)."""
GYRO_NORM_SUSPECT_RAD_S = 2.0
"""A median |angular_velocity| above this (115 deg/s, no field machine) suggests deg/s instead of rad/s."""
UNIT_CHECK_SAMPLES = 400
"""The unit checks use the median over the first this many finite IMU samples (2 s at 200 Hz)."""


def imu_units_problems(samples: np.ndarray) -> tuple[str | None, str | None]:
    """(error, warning) about the IMU's units from the median norms of its first finite ``samples`` (N, 6: gyro
    xyz, accel xyz; up to :data:`UNIT_CHECK_SAMPLES` are used): the accelerometer must be in m/s^2 (an error: every
    attitude would be wrong), a gyro far too fast for a field machine is likely deg/s (a warning: a handheld or flying
    IMU may turn that fast). None where the units look right."""
    v = np.asarray(samples, dtype=float).reshape(-1, 6)[:UNIT_CHECK_SAMPLES]
    median_gyro_rad_s = float(np.median(np.linalg.norm(v[:, :3], axis=1)))
    median_accel_m_s2 = float(np.median(np.linalg.norm(v[:, 3:], axis=1)))
    lo, hi = ACCEL_NORM_RANGE_M_S2
    err = None
    if not lo <= median_accel_m_s2 <= hi:
        guess = " (in g? multiply by 9.80665)" if 0.5 <= median_accel_m_s2 <= 2.0 else ""
        err = (f"linear_acceleration: median norm {median_accel_m_s2:.3g} m/s^2, not gravity's 9.81: not in m/s^2"
               f"{guess}; the contract is m/s^2")
    warn = None
    if median_gyro_rad_s > GYRO_NORM_SUSPECT_RAD_S:
        warn = (f"angular_velocity: median norm {median_gyro_rad_s:.3g} rad/s ({math.degrees(median_gyro_rad_s):.0f} "
                "deg/s): in deg/s? the contract is rad/s")
    return err, warn


def msgdef(type_name: str) -> str:
    """Full ``ros2msg`` schema text of a message type, dependencies appended as rosbag2 does."""
    try:
        main, deps = _MAIN[type_name]
    except KeyError:
        raise KeyError(f"no message definition for {type_name!r}; known: {sorted(_MAIN)}") from None
    parts = [main]
    for dep in deps:
        short = dep.replace("/msg/", "/")
        parts.append(_SEP + f"MSG: {short}\n" + _DEPS[dep])
    return "".join(parts)


def known_types() -> list[str]:
    """Message types fieldroll can write."""
    return sorted(_MAIN)


def stamp_to_ns(stamp: object) -> int:
    """``builtin_interfaces/Time`` (decoded object with sec, nanosec) to integer ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)  # type: ignore[attr-defined]


def ns_to_stamp(t_ns: int) -> dict[str, int]:
    """Integer ns to a ``builtin_interfaces/Time`` dict."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(t_ns: int, frame_id: str) -> dict[str, object]:
    """A ``std_msgs/Header`` dict."""
    return {"stamp": ns_to_stamp(t_ns), "frame_id": frame_id}
