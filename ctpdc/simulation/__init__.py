"""(stage placeholder)"""
