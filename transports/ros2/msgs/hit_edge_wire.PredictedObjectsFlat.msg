# Wire twin of autoware_perception_msgs/PredictedObjects (same CDR bytes).
std_msgs/Header header
PredictedObjectFlat[] objects
