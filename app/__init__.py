"""sgdapp.app"""
