"""sgdapp.policy"""
