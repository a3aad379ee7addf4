# What one sensor saw of the sky in one cycle. Every number is finite: a sensor without a
# measurement (missing, saturated, invalid voltages) has angle 0, -1 (not reported) as
# angle_stddev and degree, and a zero e_vector.
uint16 sensor_id
float64 angle               # rad, angle of polarization φ in the sensor frame, (−π/2, π/2]
float64 angle_stddev        # rad, 1σ of angle from the voltage noise (seed eq. 5)
float64 degree              # degree of polarization d, [0, 1]
geometry_msgs/Vector3 e_vector  # unit maximum-polarization direction, head frame (seed eq. 12)
bool used                   # true when the sun estimate of this cycle used this sensor
