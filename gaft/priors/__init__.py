"""gaft.priors"""
