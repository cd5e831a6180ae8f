def me_ilqg(*a, **k):
    raise NotImplementedError
