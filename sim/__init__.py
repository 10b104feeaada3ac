"""sgdapp.sim"""
