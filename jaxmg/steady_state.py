"""placeholder"""
def solve_islanded(*a, **k):
    raise NotImplementedError
