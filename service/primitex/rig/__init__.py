"""primitex.rig"""
