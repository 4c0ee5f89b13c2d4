"""Tables and plots from run results and run folders."""
