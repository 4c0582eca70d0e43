"""Device drivers and their software twins. Knows nothing about slip; never imports rigd."""
