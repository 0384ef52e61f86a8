"""gaft.adapters"""
