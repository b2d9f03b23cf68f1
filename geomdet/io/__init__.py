"""Ways in and out of geomdet beyond PNG files and its own wire format: ROS bags (`bag`), ROS 2 over rmw_zenoh
(`ros2`), a RealSense camera (`realsense`) and a Rerun viewer (`rerun_view`). Each needs an optional extra
(``geomdet[ros]``, ``[realsense]``, ``[viz]``), imported only inside the module that uses it."""
