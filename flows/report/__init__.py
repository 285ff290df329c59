"""What people look at: the Rerun recording (view), the exported map (exportmap)."""
