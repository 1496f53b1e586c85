# Wire twin of autoware_perception_msgs/PredictedObject (same CDR bytes).
uint8[16] object_id
float32 existence_probability
autoware_perception_msgs/ObjectClassification[] classification
# kinematics (PredictedObjectKinematics): initial pose / twist / acceleration with covariance,
# 127 float64 laid out as TrackedObjectFlat.kinematics, then the paths
float64[127] initial_kinematics
PredictedPath25[] predicted_paths
uint8 shape_type
geometry_msgs/Point32[] footprint
float64[3] dimensions
