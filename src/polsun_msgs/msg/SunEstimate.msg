# The least-squares sun vector of one cycle, with its uncertainty. Every number is finite: a
# cycle that estimated nothing (STATUS_INSUFFICIENT) has a zero direction, azimuth and
# elevation, and -1 (REP-145: not reported) as covariance[0], both stddevs and chi2; one whose
# covariance is unbounded (STATUS_DEGENERATE) -1 as covariance[0] and both stddevs.
uint8 STATUS_OK=0
uint8 STATUS_DEGENERATE=1   # the E-vectors do not fix the sun (parallel E-vectors, coplanar views)
uint8 STATUS_INSUFFICIENT=2 # fewer than two usable sensors
uint8 STATUS_AMBIGUOUS=3    # the sign of the sun vector cannot be resolved (sun near the head's horizon)

std_msgs/Header header      # stamp = time of observation (the voltages' stamp); frame_id = head frame
geometry_msgs/Vector3 direction   # unit sun vector, head frame
float64[9] covariance       # row-major covariance of direction's x, y, z (rank 2: tangent to the sphere)
float64 azimuth             # rad, atan2(y, x) in the head frame
float64 elevation           # rad, asin(z) in the head frame
float64 azimuth_stddev      # rad
float64 elevation_stddev    # rad
uint16[] sensors_used
string solver               # seed_lsq, eigen or ml
uint8 status
float64 chi2                # sum of squared normalised residuals of the sensors used
