"""The mock UR controller: RTDE, dashboard, script and gripper servers on loopback, backed by the
stand-in or a kinematic model."""
