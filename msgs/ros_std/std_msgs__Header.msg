# Copy of std_msgs/msg/Header (ROS 2), for schema text and the field test.
builtin_interfaces/Time stamp
string frame_id
