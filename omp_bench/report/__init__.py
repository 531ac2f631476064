"""Reading results: per-run scores from evaluation logs (scoring), the paper's tables (tables), figures (figures,
plots). Reads run folders; never trains."""
