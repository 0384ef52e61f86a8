"""Data: readers, the shared preprocessing, augmentation, DataModules, the synthetic benchmark."""
