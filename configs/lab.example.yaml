# A lab file (docs/hardware.md): the loop on a RealSense and a UR arm.
#   shapeservo goal capture --config configs/lab.example.yaml --out goal.npz
#   shapeservo run --config configs/lab.example.yaml --model broyden --feature fpfh-pca --controller gain-servo
task: lab-v0
camera:
  kind: realsense            # or rosbag (camera.rosbag.path: a ROS 1 .bag or ROS 2 bag folder)
  realsense:
    serial: null             # null: the first camera found; recording: a .db3 file plays instead
    width: 640
    height: 480
    fps: 30
    align_to_colour: true
    spatial_filter: true
    temporal_filter: true
    # eye-to-hand: the camera's pose in the robot's base frame (OpenCV axes), from your calibration
    T_world_cam: [[1, 0, 0, 0.0], [0, -1, 0, -0.6], [0, 0, -1, 0.9], [0, 0, 0, 1]]
robot:
  host: 192.168.1.10         # the UR controller (URSim: 192.168.56.101)
  kind: tool_twist           # speedL on (x, y, z, rx, ry, rz) in the base frame; or joint_velocity (speedJ)
  velocity_limit: [0.02, 0.02, 0.02, 0.1, 0.1, 0.1]   # m/s and rad/s: Safety never sends more
  position_lower: [-0.3, -0.7, 0.05, -3.2, -3.2, -3.2] # the tool's workspace box (m; the rotation vector's +-3.2 bound nothing, docs/hardware.md)
  position_upper: [0.3, -0.3, 0.5, 3.2, 3.2, 3.2]
  watchdog_hz: 4.0           # the controller stops the script if commands pause longer than 0.25 s: more than a tick's perception, feature and model (docs/hardware.md)
  dry_run: true              # log the commands, send none; set false to move the arm
object: cloth
goal: goal.npz               # shapeservo goal capture writes it
success:
  max_time_s: 30.0           # no ground truth on a real object: the servo runs this long
perception:
  mask: hsv                  # the object's colour, in HSV: hue in degrees [0, 360], wrapping through 0
  hue_range: [330, 20]       # a red cloth
  min_saturation: 0.4
  min_value: 0.2
  depth_range: [0.3, 1.5]
loop:
  explore_samples: 20
  explore_amplitude: 0.01    # m: each exploration offset, per axis, around the start
  explore_speed: 0.01
