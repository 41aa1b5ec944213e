"""Dense derivative references shared by the derivative checks (a helper module, not a test file)."""
import numpy as np


def dense_jacobian(fun, z, step=1e-6):
    """Central differences, column by column."""
    columns = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = step
        columns.append((np.asarray(fun(z + e)) - np.asarray(fun(z - e))) / (2 * step))
    return np.stack(columns, axis=-1)


def sparse_to_dense(structure, values, shape):
    """The dense matrix of (rows, cols) ``structure`` and ``values``, repeated entries summed."""
    dense = np.zeros(shape)
    np.add.at(dense, structure, values)
    return dense
