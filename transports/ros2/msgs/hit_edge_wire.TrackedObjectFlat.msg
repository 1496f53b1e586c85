# Wire twin of autoware_perception_msgs/TrackedObject (same CDR bytes).
# object_id: unique_identifier_msgs/UUID (uint8[16] uuid)
uint8[16] object_id
float32 existence_probability
autoware_perception_msgs/ObjectClassification[] classification
# kinematics (TrackedObjectKinematics), 127 float64:
#   [0:43]   pose_with_covariance: position x y z, orientation x y z w, covariance[36]
#   [43:85]  twist_with_covariance: linear x y z, angular x y z, covariance[36]
#   [85:127] acceleration_with_covariance: linear x y z, angular x y z, covariance[36]
float64[127] kinematics
uint8 orientation_availability
bool is_stationary
# shape (Shape): type, footprint (geometry_msgs/Polygon: Point32[] points), dimensions x y z
uint8 shape_type
geometry_msgs/Point32[] footprint
float64[3] dimensions
