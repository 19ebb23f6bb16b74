"""Reading the files users hand us: the restricted unpickler, feature files, the steps they carry."""
