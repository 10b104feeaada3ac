"""sgdapp.recorder"""
