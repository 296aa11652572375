"""primitex.gl"""
