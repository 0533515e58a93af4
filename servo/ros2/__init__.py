"""The controller as a ROS 2 peer over DDS (Cyclone DDS, no ROS installation): the message
types under ROS 2's names (`messages`), the process that owns the DDS participant (`peer`),
and the loop's side of it (`link`)."""
