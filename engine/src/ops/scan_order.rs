//! Step 3: the central-aware scan order of the feature grid.

/// The `(row, col)` cells of a `rows×cols` grid ring by ring from the outside
/// in; each ring clockwise from its top-left corner (top row left to right,
/// right column down, bottom row right to left, left column up), never
/// visiting a cell twice. A ring that is one row or one column is walked
/// once, left to right or top to bottom.
pub fn central_aware_scan(rows: usize, cols: usize) -> Vec<(usize, usize)> {
    let mut order = Vec::with_capacity(rows * cols);
    if rows == 0 || cols == 0 {
        return order;
    }
    let (mut top, mut bottom, mut left, mut right) = (0, rows - 1, 0, cols - 1);
    loop {
        if top == bottom {
            order.extend((left..=right).map(|c| (top, c)));
            break;
        }
        if left == right {
            order.extend((top..=bottom).map(|r| (r, left)));
            break;
        }
        order.extend((left..=right).map(|c| (top, c)));
        order.extend((top + 1..=bottom).map(|r| (r, right)));
        order.extend((left..right).rev().map(|c| (bottom, c)));
        order.extend((top + 1..bottom).rev().map(|r| (r, left)));
        if bottom - top < 2 || right - left < 2 {
            break;
        }
        top += 1;
        bottom -= 1;
        left += 1;
        right -= 1;
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_by_three() {
        assert_eq!(
            central_aware_scan(2, 3),
            vec![(0, 0), (0, 1), (0, 2), (1, 2), (1, 1), (1, 0)]
        );
    }
}
