// SinuSim load cell, "framed" protocol: "seq,counts,CS" per line at 9600 baud.
//
// Hardware and reading: as loadcell_ascii.ino (UMMA 5 kgf -> DN-AM100 set to
// 0-5 V -> A0, sum of 16 analogRead() values, 0..16368 counts; no HX711).
//
// Line: seq (decimal, 0..255, wraps), counts (decimal), CS, CRLF:
// "17,1001,56\r\n". CS is the sum of the bytes of "seq,counts" (everything
// before the second comma) modulo 256, as two upper-case hex digits. SinuSim
// counts a bad CS as a checksum error and a missing seq as a sequence gap.
//
// Rate: paced by the UART like the ascii sketch; lines are 11-14 bytes, so
// ~70-75 lines/s at 9600 baud (about half the ascii rate).

const uint8_t LOAD_CELL_PIN = A0;
const uint8_t OVERSAMPLE = 16;

uint8_t seq = 0;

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
  char payload[12];  // "255,16368" + NUL
  int n = snprintf(payload, sizeof payload, "%u,%u", (unsigned int)seq, readCounts());
  uint8_t checksum = 0;
  for (int i = 0; i < n; ++i) {
    checksum += (uint8_t)payload[i];  // wraps: mod 256
  }
  char line[16];
  snprintf(line, sizeof line, "%s,%02X", payload, checksum);
  Serial.println(line);
  ++seq;  // wraps at 256
}
