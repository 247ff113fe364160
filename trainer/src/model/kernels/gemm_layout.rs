//! How a column-major GEMM library (cuBLAS) reads a row-major strided view: which operation,
//! leading dimension and batch stride, or that it must be copied contiguous first. Plain index
//! arithmetic, so it is tested on every build; only the cuda build calls it.

/// One `[batch.., rows, cols]` operand as a column-major GEMM reads it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmLayout {
    /// False when the rows are stored one after another (the library then sees the matrix's
    /// transpose, op N); true for a transposed view stored column by column (op T).
    pub transposed: bool,
    pub leading: usize,
    /// Elements from one matrix of the batch to the next (0 without batch dimensions).
    pub batch_stride: usize,
}

/// The layout of a view of `shape` with element `strides`, if a GEMM can read it as it is: one
/// of its last two dimensions dense, the other at least as wide as a matrix row or column, and
/// the batch dimensions (those of size above 1) stepping as one.
pub fn gemm_layout(shape: &[usize], strides: &[usize]) -> Option<GemmLayout> {
    let d = shape.len();
    let (rows, cols) = (shape[d - 2], shape[d - 1]);
    let (row_stride, col_stride) = (strides[d - 2], strides[d - 1]);
    let (transposed, leading) = if col_stride == 1 && (rows == 1 || row_stride >= cols) {
        (false, if rows == 1 { cols } else { row_stride })
    } else if row_stride == 1 && (cols == 1 || col_stride >= rows) {
        (true, if cols == 1 { rows } else { col_stride })
    } else {
        return None;
    };
    // A size-1 dim's stride means nothing; the others must flatten into one batch dim.
    let batch: Vec<(usize, usize)> =
        shape[..d - 2].iter().zip(&strides[..d - 2]).filter(|(n, _)| **n > 1).map(|(n, s)| (*n, *s)).collect();
    if batch.windows(2).any(|w| w[0].1 != w[1].1 * w[1].0) {
        return None;
    }
    let batch_stride = batch.last().map_or(0, |(_, s)| *s);
    Some(GemmLayout { transposed, leading: leading.max(1), batch_stride })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_major_batch_is_read_as_it_is() {
        let got = gemm_layout(&[2, 3, 4, 5], &[60, 20, 5, 1]).unwrap();
        assert_eq!(got, GemmLayout { transposed: false, leading: 5, batch_stride: 20 });
    }

    #[test]
    fn a_transposed_view_is_read_transposed() {
        // [3, 5, 4] stored as [3, 4, 5] and transposed in its last two dims.
        let got = gemm_layout(&[3, 5, 4], &[20, 1, 5]).unwrap();
        assert_eq!(got, GemmLayout { transposed: true, leading: 5, batch_stride: 20 });
    }

    #[test]
    fn batch_dims_that_do_not_flatten_and_strided_rows_are_refused() {
        // Heads swapped with the sequence: [b, h, s, d] viewed from [b, s, h, d].
        assert_eq!(gemm_layout(&[2, 4, 8, 16], &[512, 16, 64, 1]), None);
        // Neither of the last two dims dense.
        assert_eq!(gemm_layout(&[4, 6], &[12, 2]), None);
        // Rows overlapping each other.
        assert_eq!(gemm_layout(&[4, 6], &[3, 1]), None);
    }

    #[test]
    fn size_one_dims_do_not_constrain_the_layout() {
        assert_eq!(gemm_layout(&[1, 7], &[123, 1]).unwrap().leading, 7);
        let got = gemm_layout(&[4, 1, 3, 2], &[6, 999, 2, 1]).unwrap();
        assert_eq!(got, GemmLayout { transposed: false, leading: 2, batch_stride: 6 });
    }
}
