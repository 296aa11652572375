"""primitex.synth"""
