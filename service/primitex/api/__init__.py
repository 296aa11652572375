"""primitex.api"""
