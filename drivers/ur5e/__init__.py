"""The UR5e over RTDE: wire protocol and client, URScript control program, dashboard, the `Robot`
and its kinematic model (DH)."""
