"""The robot side: frame sources and actuators (simulator, video, camera, folder, Duckiebot), the Policy
interface, kinematics, the robot loop."""
