"""Drop-in faces of other libraries' point-cloud ops on fourdrvo_ops' kernels.

``fourdrvo_ops.compat.pytorch3d`` has pytorch3d.ops' ``knn_points``, ``knn_gather``,
``sample_farthest_points`` and ``ball_query``; ``fourdrvo_ops.compat.torch_cluster`` has
torch_cluster's ``fps`` and ``knn``. Same signatures, return types and padding conventions as
those libraries (each function's docstring says where a detail differs), so switching is a change
of import::

    from fourdrvo_ops.compat.pytorch3d import knn_points      # was: from pytorch3d.ops import knn_points
    from fourdrvo_ops.compat.torch_cluster import fps, knn    # was: from torch_cluster import fps, knn

Neither library is needed (nor imported) by these modules.
"""
