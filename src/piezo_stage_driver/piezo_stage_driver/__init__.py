"""Hardware driver package (lifecycle DAC/ADC driver): not implemented yet, see issue 6."""
