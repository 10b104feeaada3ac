"""The network: point-cloud and gripper encoders, the temporal U-Net, the diffusion head that samples actions."""
