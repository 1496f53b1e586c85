# Wire twin of an autoware_perception_msgs/PredictedPath of exactly 25 poses (same CDR bytes):
# path (geometry_msgs/Pose[]): its length (always 25), then per pose position x y z and
# orientation x y z w
uint32 pose_count
float64[175] poses
# time_step (builtin_interfaces/Duration)
int32 time_step_sec
uint32 time_step_nanosec
float32 confidence
