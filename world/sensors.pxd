cpdef double wrap(double a)
