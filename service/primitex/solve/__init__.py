"""primitex.solve"""
