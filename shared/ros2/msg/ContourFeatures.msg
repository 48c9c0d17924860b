# VBT-MPC's contour features xi = (r, beta, alpha, delta) under the tactile sensor, as the
# estimator (an EKF) has them, in the sensor camera frame C (header.frame_id "sensor").
std_msgs/Header header
bool initialized              # false before the first contact: the numbers below are NaN then
float64 r                     # the contour's signed distance from the optical axis [m]
float64 beta                  # the contour's orientation in the image plane [rad]
float64 alpha                 # the sensor's tangential tilt to the contact surface [rad]
float64 delta                 # the gel's local deformation, the contour's depth [m]
float64[16] covariance        # of (r, beta, alpha, delta), row-major
float64 curvature             # of the contour under the sensor [1/m]
uint32 missing_frames         # consecutive newest frames without a contour
