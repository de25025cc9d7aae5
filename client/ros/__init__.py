"""ROS 2 in and out, with no ROS installation (rosbags decodes and encodes CDR): `messages`
(Image, CameraInfo and TFMessage into arrays, intrinsics and a TF buffer that interpolates;
pairing by stamp), `bridge` (`tcsm bridge ros2`: a robot's live topics into a map) and `publish`
(`tcsm bridge ros2-out`: the map back into ROS 2). The ROS bag reader is a recording format,
`tcsm.client.recordings.rosbag`."""
