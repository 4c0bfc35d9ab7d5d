// SinuSim load cell, "ascii" protocol: one raw reading per line at 9600 baud.
//
// Hardware: Dacell UMMA 5 kgf load cell -> Dacell DN-AM100 amplifier, voltage
// output set to span 0-5 V over the rated load (use a 1:2 divider if it is set
// to 0-10 V) -> Arduino A0. The reading is analogRead(), not an HX711.
//
// Line: the sum of 16 analogRead() values (0..16368 counts; summing gives
// 2 extra bits and averages the noise), in decimal, then CRLF (println):
// "1001\r\n". SinuSim converts counts to newtons with the calibration from
// `sinusim calibrate`; the default assumes 0 counts = 0 N and
// 16368 counts = 5 kgf.
//
// Rate: no delay on purpose. Once the 64-byte TX buffer is full, println
// waits for the UART, so the line rate is what 9600 baud allows:
// ~960 bytes/s / 7 bytes = ~137 lines/s for a 5-digit reading.

const uint8_t LOAD_CELL_PIN = A0;
const uint8_t OVERSAMPLE = 16;

unsigned int readCounts() {
  unsigned int sum = 0;  // 16 * 1023 = 16368 fits in 16 bits
  for (uint8_t i = 0; i < OVERSAMPLE; ++i) {
    sum += analogRead(LOAD_CELL_PIN);
  }
  return sum;
}

void setup() {
  Serial.begin(9600);  // 8N1
}

void loop() {
  Serial.println(readCounts());
}
