"""A selected prediction's outcome, as a code: FP, TP (matched), or duplicate FP (an FP with IoU >=
``duplicate_iou`` to a GT that another prediction matched). Written out by name (:data:`OUTCOMES`)."""

OUTCOMES = ("FP", "TP", "duplicate_FP")
FP, TP, DUPLICATE_FP = range(len(OUTCOMES))
