"""`conquer report` / `conquer show`: tables, plots and pictures from eval results."""
