"""gaft.heads"""
