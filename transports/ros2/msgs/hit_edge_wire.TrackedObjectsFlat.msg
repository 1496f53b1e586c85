# Wire twin of autoware_perception_msgs/TrackedObjects: the same CDR bytes, nested structs of
# fixed size written as their fields in order (a struct adds no bytes of its own in CDR).
std_msgs/Header header
TrackedObjectFlat[] objects
