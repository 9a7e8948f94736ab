"""realissim-ros2: the twin's state and images as ROS 2 topics over rmw_zenoh's key layout."""
