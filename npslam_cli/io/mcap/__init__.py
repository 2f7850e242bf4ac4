"""ROS 2 messages in MCAP (mcap-ros2-support), so Foxglove, RViz, `ros2 bag` or rosbags replay them.

Written: `measurements.mcap` (odometry, /tf, detections as markers in the sensor frame; for detect-ingest
also the colour and depth images, CameraInfo and the boxes as image annotations) and `map.mcap` (the
objects as covariance ellipsoids with their class and posterior, the trajectory, /tf, the ground truth).

Every log time and header stamp is on the recording's clock: from the first to the last odometry stamp.
The final map sits at the last stamp, so it overlays `measurements.mcap`; each iteration's map is a topic
of its own (`/iterations/<k>/objects`) at that stamp too. Frames: `map -> odom -> <sensor>` on /tf (the
sensor frame is dataset.json's `frame_id`) and the ground truth in `ground_truth`, tied to `map` on
/tf_static by the alignment the caller passes (the report's: `reporting.metrics.alignment`; io computes none);
measurements.mcap, with no map estimate, has `odom -> <sensor>` and `odom -> odom/ground_truth`.
Foxglove's own schemas go in as its ROS 2 definitions (`foxglove_msgs/msg/SceneUpdate`, `ImageAnnotations`),
CDR like the rest: rosbags, and so evo, cannot open an MCAP holding a protobuf schema.
The parts: `messages` (the definitions), `writer` (the file), `frames` (frames and clock), `markers` (objects as
drawn), `measurement_recording` (measurements.mcap), `map_recording` (map.mcap).
"""

from __future__ import annotations

from npslam_cli.io.mcap.frames import (  # noqa: F401
    DEFAULT_SENSOR,
    GROUND_TRUTH,
    MAP,
    ODOM,
    ODOM_GROUND_TRUTH,
    _static,
    ground_truth_edge,
    recording_span,
    sensor_frame,
)
from npslam_cli.io.mcap.map_recording import _map_stream, _run_metadata, write_map_mcap, write_report_mcap  # noqa: F401
from npslam_cli.io.mcap.markers import (  # noqa: F401
    _IDENTITY,
    DELETEALL,
    FIXED_SIZE,
    MIN_EXTENT,
    SIGMA,
    SPHERE,
    TEXT,
    Drawn,
    _labels,
    _metadata,
    drawn,
    ellipsoids,
    object_markers,
    object_scene,
    path_message,
)
from npslam_cli.io.mcap.measurement_recording import (  # noqa: F401
    ANNOTATIONS_TOPIC,
    BOXES_TOPIC,
    COLOR_INFO,
    COLOR_TOPIC,
    DEPTH_INFO,
    DEPTH_TOPIC,
    FrameMedia,
    Pinhole,
    _annotations,
    _camera_info,
    _cloud,
    _depth_image,
    _detection_markers,
    _image_markers,
    _write_media,
    write_measurement_mcap,
)
from npslam_cli.io.mcap.messages import (  # noqa: F401
    _SEP,
    ANNOTATIONS,
    FOXGLOVE_MSGS,
    MARKERS,
    MSGDEFS_FILE,
    PATH,
    POSE_STAMPED,
    SCENE,
    TF,
    VISION_MSGS,
    _shipped_msgdefs,
    generated_msgdef,
    msgdef,
    typestore,
)
from npslam_cli.io.mcap.writer import Msg, Writer, _ns, _stamp  # noqa: F401
