"""primitex.web"""
