# Parameters of the `estimator` node (orasis_uncertainty/ros/estimator_node.py declares each one
# with a description, unit and range; README section 5 lists them).
# Floats are written with a decimal point (10.0, not 10): ROS parameters are typed.
estimator:
  ros__parameters:
    base_frame: "base_link"
    odom_frame: "odom"
    output_frame: ""          # empty: publish in base_frame
    publish_rate: 10.0        # Hz
    gate_probability: 0.997   # chi-square gate on the Mahalanobis distance
    map_file: ""              # empty: start with an empty store
    # Known relations, string array. An empty YAML list has no type in ROS parameters, so the
    # node declares `relations` with dynamic typing and reads [] (or an unset value) as "none".
    relations: []
