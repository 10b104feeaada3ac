"""sgdapp.drivers"""
