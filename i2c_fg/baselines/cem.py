def cem(*a, **k):
    raise NotImplementedError
