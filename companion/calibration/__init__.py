"""`companion calibrate`: the array's sensing axes, scale factors and offsets (and the gyro terms
the pose changes show) from a recording of the vehicle set still in several orientations."""
